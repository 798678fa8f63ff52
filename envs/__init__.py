"""FewHug goal-reaching envs. Importing this package registers them with gymnasium.

    from fewhug import envs
    env = envs.make("four_rooms")           # or gymnasium.make("fewhug/four_rooms-v0")
    task = env.unwrapped                   # oracle_distance, is_success, render_state, ...
"""

import importlib
from typing import TYPE_CHECKING

from .registry import ENVS, env_id, known, make, preset, register_env, resolve

if TYPE_CHECKING:
    from .base import GoalEnv
    from .four_rooms import FourRooms
    from .maze import Maze
    from .planar import ACTION_DIRECTIONS, NOOP_ACTION, PlanarWallEnv, action_index

# the classes on first use: every process reads its env's preset from here (fewhug.config), and the router and
# the recorder need no more of it (planar.py imports OpenCV, ~15 MB a process)
_LAZY = {"GoalEnv": "base", "FourRooms": "four_rooms", "Maze": "maze", "ACTION_DIRECTIONS": "planar",
         "NOOP_ACTION": "planar", "PlanarWallEnv": "planar", "action_index": "planar"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ACTION_DIRECTIONS",
    "ENVS",
    "NOOP_ACTION",
    "FourRooms",
    "GoalEnv",
    "Maze",
    "PlanarWallEnv",
    "action_index",
    "env_id",
    "known",
    "make",
    "preset",
    "register_env",
    "resolve",
]
