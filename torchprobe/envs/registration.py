"""Gymnasium ids of the torchprobe scenes, and ``make_env``.

Entry points are module-qualified strings, so a worker process that imports
``torchprobe.envs`` (which calls :func:`register_envs`) can ``gymnasium.make``
them, and the env module itself is only imported when an env is made.
:func:`register_envs` is idempotent: it skips ids already in the registry.
"""
from __future__ import annotations

from typing import Any

import gymnasium

#: The generic lane-change id (config from ``config=``; default scene A.1).
LANE_CHANGE_ID = "torchprobe/LaneChange-v0"
_LANE_CHANGE_ENTRY = "torchprobe.envs.lane_change:LaneChangeEnv"

#: One id per lane-change preset: scene name -> gymnasium id.
LANE_CHANGE_SCENE_IDS = {
    "A.1": "torchprobe/LaneChange-A1-v0",
    "A.2": "torchprobe/LaneChange-A2-v0",
    "A.3": "torchprobe/LaneChange-A3-v0",
    "B.1": "torchprobe/LaneChange-B1-v0",
    "B.2": "torchprobe/LaneChange-B2-v0",
    "MC": "torchprobe/LaneChange-MC-v0",
}

#: The intersection scenes (paper Sec. V-E): scene name -> gymnasium id.
INTERSECTION_ID = "torchprobe/Intersection-v0"
INTERSECTION_MC_ID = "torchprobe/Intersection-MC-v0"
INTERSECTION_SCENE_IDS = {"fixed": INTERSECTION_ID, "MC": INTERSECTION_MC_ID}
_INTERSECTION_ENTRY = "torchprobe.envs.intersection:IntersectionEnv"


def register_envs() -> list[str]:
    """Register every torchprobe id not registered yet; returns the ids it added."""
    added = []
    wanted = [(LANE_CHANGE_ID, {}, _LANE_CHANGE_ENTRY)]
    wanted += [(i, {"config": {"scene": name}}, _LANE_CHANGE_ENTRY) for name, i in LANE_CHANGE_SCENE_IDS.items()]
    wanted += [(i, {"config": {"scene": name}}, _INTERSECTION_ENTRY) for name, i in INTERSECTION_SCENE_IDS.items()]
    for env_id, kwargs, entry in wanted:
        if env_id in gymnasium.registry:
            continue
        # no max_episode_steps: the env truncates itself on an integer step count
        gymnasium.register(id=env_id, entry_point=entry, kwargs=kwargs)
        added.append(env_id)
    return added


def is_intersection(scene: str) -> bool:
    """Whether a scene name names an intersection scene ("intersection", "intersection_mc", ...)."""
    return str(scene).strip().lower().replace("-", "_").startswith("intersection")


def make_env(scene: str, render_mode: str | None = None, **overrides: Any) -> gymnasium.Env:
    """``gymnasium.make`` a preset scene with some config fields overridden.

    Args:
        scene: a lane-change preset name: "A.1", "A.2", "A.3", "B.1", "B.2",
            "MC" (also "a1", "lane_change_mc", ...), or "intersection" /
            "intersection_mc" (paper Sec. V-E).
        render_mode: None, "rgb_array" or "human".
        **overrides: LaneChangeConfig (or IntersectionConfig) fields, e.g. ``seed=3`` or
            ``randomization={"p_defensive": 0.3}`` (nested dicts allowed).
    """
    if is_intersection(scene):
        from .intersection import intersection_scene
        from .intersection import scene_name as intersection_scene_name

        register_envs()
        name = intersection_scene_name(scene)  # "intersection" -> "fixed", "intersection_mc" -> "MC"
        cfg = intersection_scene(name, **overrides)
        return gymnasium.make(INTERSECTION_SCENE_IDS[name], render_mode=render_mode, config={"scene": cfg})
    from .lane_change import lane_change_scene, scene_name

    register_envs()
    name = scene_name(scene)
    cfg = lane_change_scene(name, **overrides)
    return gymnasium.make(LANE_CHANGE_SCENE_IDS[name], render_mode=render_mode, config={"scene": cfg})
