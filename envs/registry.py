"""Gymnasium registration of the FewHug envs and a short-name ``make``.

Every env is registered as ``fewhug/<name>-v0`` with its episode length as the TimeLimit.
``make("four_rooms", goal=[...])`` forwards kwargs to the env constructor (and gymnasium's own
``max_episode_steps=`` / ``render_mode=`` keywords work as usual). Use ``env.unwrapped`` for the
task functions (``oracle_distance``, ``is_success``, ``render_state``, ``scripted_demo``, ...).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import warnings
from collections.abc import Callable

import gymnasium as gym

from . import presets

NAMESPACE = "fewhug"

#: short name -> gymnasium id
ENVS: dict[str, str] = {}
#: short name -> the config values its runs start from (``envs/presets.py``; ``fewhug.config.defaults_for``)
PRESETS: dict[str, dict] = {}


def env_id(name: str) -> str:
    return f"{NAMESPACE}/{name}-v0"


def register_env(name: str, entry_point: str | Callable[..., gym.Env], max_episode_steps: int,
                 preset: dict | None = None, **kwargs) -> str:
    """Register an env under the short ``name`` (id ``fewhug/<name>-v0``); returns the id.

    ``entry_point`` is ``"package.module:ClassName"`` or a callable returning the env; ``preset`` the
    config values its runs start from, nested like the config (``{"selector": {"temperature": 0.3}}``);
    ``kwargs`` become default constructor kwargs. Registering the same name again replaces the entry.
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
    PRESETS.pop(name, None)
    if preset:
        PRESETS[name] = preset
    return gid


def preset(name: str) -> dict:
    """The preset registered with the env ``name`` ({} for none: a ``package.module:ClassName`` env, say);
    an unknown short name loads the ``fewhug.envs`` entry points first, as ``resolve`` does."""
    if name not in ENVS and ":" not in name:
        load_entry_points()
    return PRESETS.get(name, {})


ENTRY_POINT_GROUP = "fewhug.envs"
_entry_points_loaded = False


def resolve(name: str) -> str:
    """The gymnasium id for an env name, importing what it names. Accepted, in this order:

    - a short name registered here (``four_rooms``), also by an installed package through the
      ``fewhug.envs`` entry-point group (each entry loaded on the first unknown name: a module that
      calls ``register_env`` on import, a function that does, or an env class with ``max_episode_steps``);
    - ``package.module:ClassName``: an env class (``max_episode_steps`` as a class attribute) or a
      function returning an env, imported in every process that makes it, registered as ``name``;
    - ``package.module:registered_id``: the module is imported (it registers), then the id is a short
      name of ours or any gymnasium id, as ``gymnasium.make`` accepts.
    """
    if name in ENVS:
        return ENVS[name]
    if ":" in name:
        module_name, _, attr = name.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as e:
            raise ValueError(f"env {name!r}: cannot import {module_name!r} ({e})") from None
        if attr in ENVS:
            return ENVS[attr]
        if attr in gym.registry:
            return attr
        target = getattr(module, attr, None)
        if target is None:
            raise ValueError(f"env {name!r}: {module_name} has no {attr!r} and registers no env of that name")
        return _register_target(name, target)
    load_entry_points()
    if name in ENVS:
        return ENVS[name]
    raise ValueError(f"unknown env {name!r}; known envs: {sorted(ENVS)}, or give package.module:ClassName")


def _register_target(name: str, target) -> str:
    """Register an env class (or a factory with ``max_episode_steps``) under the id for ``name``."""
    steps = getattr(target, "max_episode_steps", None)
    if not callable(target) or not isinstance(steps, int) or steps <= 0:
        raise ValueError(f"env {name!r}: expected an env class or factory with an int max_episode_steps > 0 "
                         f"(the episode length T), got {target!r}")
    gid = f"{NAMESPACE}/{name.replace(':', '.')}-v0"
    if gid not in gym.registry:
        gym.register(id=gid, entry_point=target, max_episode_steps=steps)
    ENVS[name] = gid
    return gid


def load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            target = ep.load()  # a module registers on import
        except Exception as e:  # one broken plug-in must not hide the others
            warnings.warn(f"{ENTRY_POINT_GROUP} entry point {ep.name!r} ({ep.value}) failed to load: {e}",
                          stacklevel=2)
            continue
        if isinstance(target, type) or hasattr(target, "max_episode_steps"):
            if ep.name not in ENVS:
                _register_target(ep.name, target)
        elif callable(target):
            target()  # a function that calls register_env


def make(name: str, **kwargs) -> gym.Env:
    """``gymnasium.make`` of the env ``name`` (see ``resolve``), kwargs to its constructor."""
    return gym.make(resolve(name), **kwargs)


def known(name: str) -> bool:
    """Whether ``name`` resolves to an env (imports what it names)."""
    try:
        resolve(name)
        return True
    except ValueError:
        return False


register_env("four_rooms", "fewhug.envs.four_rooms:FourRooms", max_episode_steps=70, preset=presets.FOUR_ROOMS)
register_env("maze", "fewhug.envs.maze:Maze", max_episode_steps=250, preset=presets.MAZE)
# the simulator envs import MuJoCo / PyBullet on make, not here
register_env("pusher_walls", "fewhug.envs.pusher_walls:PusherWalls", max_episode_steps=150,  # MuJoCo
             preset=presets.PUSHER_WALLS)
register_env("block_stacking", "fewhug.envs.block_stacking:BlockStacking", max_episode_steps=10,  # PyBullet
             preset=presets.BLOCK_STACKING)
# block stacking seen through 64x64 synthetic views (its own name: its own config preset)
register_env("block_stacking_image", "fewhug.envs.block_stacking:BlockStacking", max_episode_steps=10,
             preset=presets.BLOCK_STACKING_IMAGE, image_obs=True)
# block stacking with a stepping tool and a divider between the cubes and the spot (T = 70)
register_env("block_stacking_divider", "fewhug.envs.block_stacking_divider:BlockStackingDivider",
             max_episode_steps=70, preset=presets.BLOCK_STACKING_DIVIDER)
register_env("bandu", "fewhug.envs.bandu:Bandu", max_episode_steps=12, preset=presets.BANDU)  # PyBullet
# Bandu with a stepping tool and a divider between the objects and the castle (T = 90)
register_env("bandu_divider", "fewhug.envs.bandu_divider:BanduDivider", max_episode_steps=90,
             preset=presets.BANDU_DIVIDER)
register_env("kitchen", "fewhug.envs.kitchen:Kitchen", max_episode_steps=200,  # MuJoCo, gymnasium-robotics assets
             preset=presets.KITCHEN)
# four rooms through 64x64 images: its own name for its own preset (make("four_rooms", image_obs=True) is the same env)
register_env("four_rooms_image", "fewhug.envs.four_rooms:FourRooms", max_episode_steps=70,
             preset=presets.FOUR_ROOMS_IMAGE, image_obs=True)
