"""Gymnasium registration of the FewHug envs and a short-name ``make``.

Every env is registered as ``fewhug/<name>-v0`` with its episode length as the TimeLimit.
``make("four_rooms", goal=[...])`` forwards kwargs to the env constructor (and gymnasium's own
``max_episode_steps=`` / ``render_mode=`` keywords work as usual). Use ``env.unwrapped`` for the
task functions (``oracle_distance``, ``is_success``, ``render_state``, ``scripted_demo``, ...).
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym

NAMESPACE = "fewhug"

#: short name -> gymnasium id
ENVS: dict[str, str] = {}


def env_id(name: str) -> str:
    return f"{NAMESPACE}/{name}-v0"


def register_env(name: str, entry_point: str | Callable[..., gym.Env], max_episode_steps: int,
                 **kwargs) -> str:
    """Register an env under the short ``name`` (id ``fewhug/<name>-v0``); returns the id.

    ``entry_point`` is ``"package.module:ClassName"`` or a callable returning the env; ``kwargs``
    become default constructor kwargs. Registering the same name again replaces the entry.
    """
    if not name or not name.replace("_", "").isalnum():
        raise ValueError(f"name must be letters, digits and underscores, got {name!r}")
    if int(max_episode_steps) <= 0:
        raise ValueError(f"max_episode_steps must be > 0, got {max_episode_steps!r}")
    gid = env_id(name)
    if gid in gym.registry:
        del gym.registry[gid]
    gym.register(id=gid, entry_point=entry_point, max_episode_steps=int(max_episode_steps), kwargs=kwargs)
    ENVS[name] = gid
    return gid


def make(name: str, **kwargs) -> gym.Env:
    """``gymnasium.make("fewhug/<name>-v0", **kwargs)`` for a registered short name."""
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; known envs: {sorted(ENVS)}")
    return gym.make(ENVS[name], **kwargs)


register_env("four_rooms", "envs.four_rooms:FourRooms", max_episode_steps=70)
register_env("maze", "envs.maze:Maze", max_episode_steps=250)
register_env("pusher_walls", "envs.pusher_walls:PusherWalls", max_episode_steps=150)  # MuJoCo, imported on make
register_env("block_stacking", "envs.block_stacking:BlockStacking", max_episode_steps=10)  # PyBullet, imported on make
# block stacking seen through 64x64 synthetic views (its own name: its own config preset)
register_env("block_stacking_image", "envs.block_stacking:BlockStacking", max_episode_steps=10, image_obs=True)
register_env("bandu", "envs.bandu:Bandu", max_episode_steps=12)  # PyBullet, imported on make
register_env("kitchen", "envs.kitchen:Kitchen", max_episode_steps=200)  # MuJoCo, gymnasium-robotics assets
