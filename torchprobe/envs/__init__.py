"""highway-env scenes of torchprobe, registered with gymnasium on import.

- :mod:`.lane_change`: the paper's lane change (A.1-A.3), time-varying (B.1, B.2)
  and Monte Carlo scenes, with reactive :mod:`.reward_driver` agents.
- :mod:`.intersection`: the unsignalised intersection (paper Sec. V-E), N = 7
  vehicles driven by highway-env's IDM with routes, fixed and Monte Carlo.
- :mod:`.observe`: the raw arrays of a scene observation (agent histories,
  candidate lanes) from a running env.

Importing this package registers the gymnasium ids (``torchprobe/LaneChange-v0``
and one per preset, see :data:`LANE_CHANGE_SCENE_IDS`); the env modules are
imported lazily by ``gymnasium.make``.
"""
from .registration import (INTERSECTION_ID, INTERSECTION_MC_ID, INTERSECTION_SCENE_IDS, LANE_CHANGE_ID,
                           LANE_CHANGE_SCENE_IDS, is_intersection, make_env, register_envs)

register_envs()

__all__ = ["INTERSECTION_ID", "INTERSECTION_MC_ID", "INTERSECTION_SCENE_IDS", "LANE_CHANGE_ID",
           "LANE_CHANGE_SCENE_IDS", "is_intersection", "make_env", "register_envs"]
