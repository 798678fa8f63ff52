"""FewHug goal-reaching envs. Importing this package registers them with gymnasium.

    from fewhug import envs
    env = envs.make("four_rooms")           # or gymnasium.make("fewhug/four_rooms-v0")
    task = env.unwrapped                   # oracle_distance, is_success, render_state, ...
"""

from .base import GoalEnv
from .four_rooms import FourRooms
from .maze import Maze
from .planar import ACTION_DIRECTIONS, NOOP_ACTION, PlanarWallEnv, action_index
from .registry import ENVS, env_id, known, make, register_env, resolve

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
    "register_env",
    "resolve",
]
