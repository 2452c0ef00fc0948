"""The probing planner as a controller for highway-env's own environments.

:class:`ProbingController` drives any highway-env env with continuous actions
from its road (``env.unwrapped.road`` / ``.vehicle``): the N nearest agents with
their histories, the ego's route through the road network, prediction, the
particle belief and the planner, mapped onto the env's ``[-1, 1]²`` action.
:mod:`.stock` sets the stock envs up for it (10 Hz, continuous actions, a
working reward for the roundabout)::

    from torchprobe.config import PlannerConfig
    from torchprobe.control import ProbingController, make_stock_env

    env = make_stock_env("highway-v0")
    ctrl = ProbingController(PlannerConfig(name="probing"), predictor="glk_speed")
    obs, info = env.reset(seed=0)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(ctrl.act(env))
        done = terminated or truncated
    print(ctrl.last.progress, ctrl.last.agent_phi())    # metres along the route; (vehicle, φ̂) per agent

or, as a gymnasium wrapper (:class:`ProbingWrapper`: ``step()`` plans and acts,
``step(action)`` acts and plans in shadow mode, ``info["torchprobe"]`` reports).
"""
from .config import ControllerConfig
from .controller import (ControlStep, ProbingController, action_from_controls, assign_slots, braking_action,
                         continuous_action_type, control_period)
from .road import RouteTracker, planned_roads, route_reference_candidates, speed_cap
from .stock import (CONTROL_FREQUENCIES, FIXED_IDS, ContinuousRewardMixin, ContinuousRoundaboutEnv, make_stock_env,
                    register_stock_envs, stock_config)
from .wrapper import ProbingWrapper

__all__ = ["CONTROL_FREQUENCIES", "ContinuousRewardMixin", "ContinuousRoundaboutEnv", "ControlStep",
           "ControllerConfig", "FIXED_IDS", "ProbingController", "ProbingWrapper", "RouteTracker", "action_from_controls",
           "assign_slots", "braking_action", "continuous_action_type", "control_period", "make_stock_env",
           "planned_roads", "register_stock_envs", "route_reference_candidates", "speed_cap", "stock_config"]
