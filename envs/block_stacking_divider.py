"""Block stacking behind a divider: the three cubes of ``block_stacking``, moved by a tool that steps.

``block_stacking`` teleports the tool to any table point in one primitive, so random primitives
and hindsight relabelling teach single-cube moves that compose into the tower: there gcsl is as
fast as the oracle (bench/results/README.md). Here the tool steps 0.05 at a time and a divider
with a gap at the back stands between the cubes and the target (``envs/divider.py``: the stepping
tool, the divider, the oracle measured around it, the breadth-first scripted demo).

Top view (metres, y away from the camera)::

     y=+0.20 +----------------+  +----------------+
             |              gap                   |   T: the target spot (-0.10, -0.10)
             |                |  b                |   r, g, b: the cubes' starts
             |                |                   |      red (0.10, -0.10), green (0.15, 0.00),
             |                |       g           |      blue (0.05, 0.10)
             |                |                   |   o: the tool's start (0.15, -0.15)
             |       T        |    r              |
             |                |       o           |
     y=-0.20 +----------------+-------------------+
          x=-0.20           x=0               x=+0.20

The divider is the band |x| < ``WALL_HALF`` below y = ``GAP_LO``. The tool stays on the 0.05 lattice
of its (jittered) start, on which the cubes and the target lie. The shortest solution is 50 steps
(``scripted_demo``); T = 70.

State, goal, success and the staged oracle are ``block_stacking``'s, with the distances measured
around the divider and ``stage_bonus`` 2.5 (a stage's distance is at most ~1.7 here).
"""

from __future__ import annotations

from .base import check_image_obs
from .block_stacking import WORKSPACE_HALF, BlockStacking, start_state, tower_state
from .divider import N_ACTIONS, TOGGLE, Divider, DividerTool

__all__ = ["BlockStackingDivider", "N_ACTIONS", "TOGGLE"]

STEP = 0.05
WALL_HALF = 0.02           # more than the start jitter: the lattice column nearest x = 0 lies inside it
GAP_LO = 0.125             # the gap: the divider ends at y = 0.125; the lattice rows 0.15 and 0.20 pass
DIVIDER = Divider(WALL_HALF, GAP_LO, WORKSPACE_HALF)
GAP_CENTRE = DIVIDER.gap_centre
in_divider = DIVIDER.contains
around_divider = DIVIDER.around
BONUS = 2.5

TARGET_XY = (-0.10, -0.10)
START_TOOL = (0.15, -0.15)
START_BLOCKS = ((0.10, -0.10), (0.15, 0.00), (0.05, 0.10))
DEFAULT_GOAL = tuple(tower_state(TARGET_XY).tolist())
DEFAULT_START = tuple(start_state(START_TOOL, START_BLOCKS).tolist())


class BlockStackingDivider(DividerTool, BlockStacking):
    """Three cubes, a tool that steps 0.05 at a time, a divider with a gap (module docstring).

    Kwargs as ``BlockStacking`` (``goal``: 12 numbers or the target spot x, y; ``start``;
    ``start_jitter`` at most 0.01, so the lattice column nearest the divider stays inside it;
    ``n_substeps``: physics steps after a place; ``render_mode``). No image observations.
    """

    label_instructions = (
        "A grey suction tool is building a tower of three cubes. The goal is drawn as coloured outlines "
        "above the yellow square: red at the bottom, then green, then blue on top. The tool cannot cross the "
        "dark divider in the middle of the table, only the gap at its far end. In which picture is the robot "
        "closer to finishing that tower? More cubes correctly in place (red first, then green on red, then blue "
        "on green) counts most; otherwise prefer the picture where the next cube is held or closer to its place, "
        "going round through the gap.")

    max_episode_steps = 70
    stage_bonus = BONUS
    divider = DIVIDER
    step_size = STEP

    def __init__(self, goal=DEFAULT_GOAL, start=DEFAULT_START, start_jitter: float = 0.01,
                 n_substeps: int = 80, render_mode: str | None = None, image_obs: bool = False):
        if check_image_obs(image_obs):
            raise ValueError("block_stacking_divider has no image observations")
        super().__init__(goal, start, start_jitter, n_substeps, render_mode)
