"""Bandu behind a divider: the castle of ``bandu``, built by a tool that steps (``envs/divider.py``).

``bandu`` teleports the tool to any table point in one primitive, and its random primitives are
aimed at the objects, so gcsl builds the castle as fast as the oracle (bench/results/README.md).
Here, as in ``block_stacking_divider``, the tool steps ``STEP`` = 0.034 at a time and picks or places
where it is, and a divider with a gap at the back stands between the objects and the castle.

The step is 0.034, not block stacking's 0.05, so the castle lies on the tool's lattice: the prism and
the block stand 0.036 and 0.032 off the cylinder's centre (``envs/bandu.py``), 2 mm off one lattice
step either side of it. The castle's spot is (-0.102, 0.102), a lattice point of the default start.

Top view (metres, y away from the camera)::

     y=+0.20 +----------------+  +----------------+   o: the tool's start (0.170, 0.170)
             |   __          gap  s             o |   C: the castle: the cylinder at (-0.102, 0.102),
             |  /  \\           |                  |      the prism at -0.136, the block and the star
             | | pCb |          |                  |      at -0.068
             |  \\__/           |    p       b     |   starts: cylinder c (0.102, -0.102),
             |                  |                  |      prism p (0.068, 0.034), block b (0.170, 0.034),
             |                  |         c        |      star s (0.102, 0.136)
     y=-0.20 +----------------+-------------------+
          x=-0.20           x=0               x=+0.20

The divider is the band |x| < 0.02 below y = 0.12; the lattice rows 0.136 and 0.170 pass through the
gap. The shortest solution is 66 steps (``scripted_demo`` plans it by breadth-first search); T = 90.

State, goal, success and the staged oracle are ``bandu``'s (the objects' heights included), with the
distances measured around the divider and ``stage_bonus`` 2.5 (more than any one stage's distance,
which is at most ~1.9 here: the arm at carry height to the object, then the object to its place,
each through the gap). Physics runs only after a place.
"""

from __future__ import annotations

from .bandu import WORKSPACE_HALF, Bandu, castle_state, start_state
from .divider import N_ACTIONS, TOGGLE, Divider, DividerTool

__all__ = ["BanduDivider", "N_ACTIONS", "TOGGLE"]

STEP = 0.034
DIVIDER = Divider(wall_half=0.02, gap_lo=0.12, workspace_half=WORKSPACE_HALF)
BONUS = 2.5

TARGET_XY = (-0.102, 0.102)
START_TOOL = (0.170, 0.170)
START_OBJECTS = ((0.102, -0.102), (0.068, 0.034), (0.170, 0.034), (0.102, 0.136))
DEFAULT_GOAL = tuple(castle_state(TARGET_XY).tolist())
DEFAULT_START = tuple(start_state(START_TOOL, START_OBJECTS).tolist())


class BanduDivider(DividerTool, Bandu):
    """Bandu's four objects, a tool that steps 0.034 at a time, a divider with a gap (module docstring).

    Kwargs as ``Bandu`` (``goal``: 15 numbers or the castle's spot x, y; ``start``; ``start_jitter`` at
    most 0.01, so the lattice column nearest the divider stays inside it and the castle within the
    in-place tolerance of the lattice; ``n_substeps``: physics steps after a place; ``render_mode``).
    """

    label_instructions = (
        "A grey suction tool is building a small castle. The goal is drawn as coloured outlines over the "
        "pale disc: the red cylinder is the base, the blue triangle lies on its left half, the green block "
        "stands on its right half and the yellow star lies on top of the green block. The tool cannot cross "
        "the dark divider in the middle of the table, only the gap at its far end. In which picture is the "
        "robot closer to finishing that castle? More pieces correctly in place, in the order red, blue, green, "
        "yellow, counts most; otherwise prefer the picture where the next piece is held or closer to its "
        "place, going round through the gap.")

    max_episode_steps = 90
    stage_bonus = BONUS
    divider = DIVIDER
    step_size = STEP

    def __init__(self, goal=DEFAULT_GOAL, start=DEFAULT_START, start_jitter: float = 0.01,
                 n_substeps: int = 80, render_mode: str | None = None):
        super().__init__(goal, start, start_jitter, n_substeps, render_mode)
