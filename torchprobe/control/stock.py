"""highway-env's own environments, set up for :class:`~torchprobe.control.ProbingController`.

:func:`stock_config` is the config for 10 Hz continuous control of a stock env:
``policy_frequency`` 10 and ``simulation_frequency`` 20 (a multiple: with the
stock 15 Hz, ten steps simulate 0.667 s while ``env.time`` says 1 s), and
``ContinuousAction``. A user config replaces highway-env's nested dicts whole,
so the action dict is built here: an env whose own default action already is
``ContinuousAction`` keeps its settings (``intersection-v1``: ``dynamical: True``
and steering ±60°; see :mod:`.controller` for what the dynamical bicycle means
for the action mapping), any other gets ``{"type": "ContinuousAction"}``
(acceleration ±5 m/s², steering ±45°, kinematic).

The roundabouts and merges (``roundabout-v0`` / ``-v1``, ``merge-v0`` / ``-v1`` and
their ``-generic`` variants) cannot run with continuous actions as they are: their
reward tests ``action in [0, 2]`` (a discrete lane change), which raises on an array
already inside ``reset()`` (``gymnasium.make`` itself fails).
:class:`ContinuousRewardMixin` gives them a reward that works: the same terms, the
lane-change term 0 (a continuous action is no discrete lane change). ``two-way-v0``'s
reward reads a discrete-action ego's speed index; :class:`ContinuousTwoWayEnv` maps
the speed instead. The fixed classes are registered as ``torchprobe/<stock id>``
(:data:`FIXED_IDS`), and :func:`make_stock_env` picks them for the stock ids. The
roundabouts' also carry ``"destination": "nxs"`` in their config: the exit the stock
env plans the ego's route to (its ``plan_route_to("nxs")`` is skipped for a
continuous-action ego, which has no route), so the controller drives the same route.

Example:
    env = make_stock_env("roundabout-v0")          # torchprobe/roundabout-v0, 10 Hz, continuous
    obs, info = env.reset(seed=0)
"""
from __future__ import annotations

import importlib
import inspect
import warnings
from typing import Any, Optional

import gymnasium
import numpy as np
from highway_env import utils
from highway_env.envs.merge_env import ConnectedLaneMergeEnv, ConnectedLaneMergeGenericEnv, MergeEnv, MergeGenericEnv
from highway_env.envs.roundabout_env import (ConnectedLaneRoundaboutEnv, ConnectedLaneRoundaboutGenericEnv,
                                             RoundaboutEnv, RoundaboutGenericEnv)
from highway_env.envs.two_way_env import TwoWayEnv
from highway_env.vehicle.controller import MDPVehicle

#: The stock ids whose reward raises with continuous actions -> the fixed ids registered here.
FIXED_IDS = {
    "roundabout-v0": "torchprobe/roundabout-v0",
    "roundabout-v1": "torchprobe/roundabout-v1",
    "merge-v0": "torchprobe/merge-v0",
    "merge-v1": "torchprobe/merge-v1",
    "merge-generic-v0": "torchprobe/merge-generic-v0",
    "merge-generic-v1": "torchprobe/merge-generic-v1",
    "roundabout-generic-v0": "torchprobe/roundabout-generic-v0",
    "roundabout-generic-v1": "torchprobe/roundabout-generic-v1",
    "two-way-v0": "torchprobe/two-way-v0",
}
_ENTRIES = {
    "torchprobe/roundabout-v0": "torchprobe.control.stock:ContinuousRoundaboutEnv",
    "torchprobe/roundabout-v1": "torchprobe.control.stock:ContinuousConnectedLaneRoundaboutEnv",
    "torchprobe/merge-v0": "torchprobe.control.stock:ContinuousMergeEnv",
    "torchprobe/merge-v1": "torchprobe.control.stock:ContinuousConnectedLaneMergeEnv",
    "torchprobe/merge-generic-v0": "torchprobe.control.stock:ContinuousMergeGenericEnv",
    "torchprobe/merge-generic-v1": "torchprobe.control.stock:ContinuousConnectedLaneMergeGenericEnv",
    "torchprobe/roundabout-generic-v0": "torchprobe.control.stock:ContinuousRoundaboutGenericEnv",
    "torchprobe/roundabout-generic-v1": "torchprobe.control.stock:ContinuousConnectedLaneRoundaboutGenericEnv",
    "torchprobe/two-way-v0": "torchprobe.control.stock:ContinuousTwoWayEnv",
}

#: 10 Hz control, 20 Hz simulation: one env.step = 2 sub-steps of 0.05 s = the planner's dt.
CONTROL_FREQUENCIES = {"policy_frequency": 10, "simulation_frequency": 20}


class ContinuousRewardMixin:
    """The env's reward terms with a continuous action: the discrete lane-change
    test (``action in [0, 2]``, ambiguous for an array) sees no lane change."""

    def _rewards(self, action):
        if not np.isscalar(action):  # an array (or None): not one of the discrete meta-actions
            action = None
        return super()._rewards(action)


class RoundaboutDestinationMixin:
    """The ego's destination (the stock env's ``"nxs"``) in the roundabout's config."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config["destination"] = "nxs"
        return config


class ContinuousRoundaboutEnv(ContinuousRewardMixin, RoundaboutDestinationMixin, RoundaboutEnv):
    """``roundabout-v0`` with a reward that works under continuous actions, and the
    ego's destination in its config."""


class ContinuousConnectedLaneRoundaboutEnv(ContinuousRewardMixin, RoundaboutDestinationMixin,
                                           ConnectedLaneRoundaboutEnv):
    """``roundabout-v1`` (connected-lane neighbours) with the same fixes."""


class ContinuousRoundaboutGenericEnv(ContinuousRewardMixin, RoundaboutDestinationMixin, RoundaboutGenericEnv):
    """``roundabout-generic-v0`` with the same fixes as ``roundabout-v0``."""


class ContinuousConnectedLaneRoundaboutGenericEnv(ContinuousRewardMixin, RoundaboutDestinationMixin,
                                                  ConnectedLaneRoundaboutGenericEnv):
    """``roundabout-generic-v1`` with the same fixes."""


class ContinuousMergeEnv(ContinuousRewardMixin, MergeEnv):
    """``merge-v0`` with a reward that works under continuous actions."""


class ContinuousConnectedLaneMergeEnv(ContinuousRewardMixin, ConnectedLaneMergeEnv):
    """``merge-v1`` with a reward that works under continuous actions."""


class ContinuousMergeGenericEnv(ContinuousRewardMixin, MergeGenericEnv):
    """``merge-generic-v0`` with a reward that works under continuous actions."""


class ContinuousConnectedLaneMergeGenericEnv(ContinuousRewardMixin, ConnectedLaneMergeGenericEnv):
    """``merge-generic-v1`` with a reward that works under continuous actions."""


class ContinuousTwoWayEnv(TwoWayEnv):
    """``two-way-v0`` with a reward that works under continuous actions: its speed term
    reads a discrete-action vehicle's speed index, here the speed mapped linearly over
    the same target speeds (0 at the lowest, 1 at the highest), and its lane term the
    lane the ego is in instead of the one it targets."""

    def _rewards(self, action) -> dict[str, float]:
        neighbours = self.road.network.all_side_lanes(self.vehicle.lane_index)
        speeds = MDPVehicle.DEFAULT_TARGET_SPEEDS
        scaled = utils.lmap(self.vehicle.speed, [speeds[0], speeds[-1]], [0, 1])
        return {"high_speed_reward": float(np.clip(scaled, 0, 1)),
                "left_lane_reward": (len(neighbours) - 1 - self.vehicle.lane_index[2]) / max(len(neighbours) - 1, 1)}


def register_stock_envs() -> list[str]:
    """Register the fixed ids not registered yet; returns the ids it added."""
    added = []
    for env_id, entry in _ENTRIES.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry)
            added.append(env_id)
    return added


def resolve_id(env_id: str) -> str:
    """The id to make: the fixed one for a stock id whose reward raises, else ``env_id``."""
    return FIXED_IDS.get(env_id, env_id)


def env_class(env_id: str) -> type:
    """The class ``gymnasium.make`` would build for a stock id (without making the env)."""
    entry = gymnasium.spec(resolve_id(env_id)).entry_point
    if callable(entry):
        return entry
    module, name = str(entry).split(":")
    return getattr(importlib.import_module(module), name)


def _takes(cls: type, name: str) -> bool:
    """Whether ``cls(...)`` accepts keyword ``name``."""
    params = inspect.signature(cls.__init__).parameters
    return name in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def stock_config(env_id: str, dynamical: Optional[bool] = None, **overrides: Any) -> dict:
    """The config for 10 Hz continuous control of a stock highway-env env.

    Args:
        env_id: e.g. "highway-v0", "roundabout-v0", "intersection-v1".
        dynamical: the ego's model: None keeps the env's own (``intersection-v1``:
            the dynamical bicycle), False the kinematic bicycle, True the dynamical one.
        overrides: other top-level config keys (``vehicles_count=20``, ``duration=15``);
            a nested dict given here replaces the default one whole, as in highway-env.
    """
    defaults = env_class(env_id).default_config()
    own = dict(defaults.get("action", {}))
    action = own if own.get("type") == "ContinuousAction" else {"type": "ContinuousAction"}
    if dynamical is not None:
        action["dynamical"] = bool(dynamical)
    config: dict = {**CONTROL_FREQUENCIES, "action": action}
    if defaults.get("observation", {}).get("type") == "TimeToCollision":
        # the time-to-collision grid is built over a discrete-action ego's target speeds
        # (two-way-v0, u-turn-v0): a continuous-action ego has none
        config["observation"] = {"type": "Kinematics"}
    config.update(overrides)
    return config


def make_stock_env(env_id: str, render_mode: Optional[str] = None, dynamical: Optional[bool] = None,
                   **overrides: Any) -> gymnasium.Env:
    """``gymnasium.make`` a stock env with :func:`stock_config` (the fixed class for
    the roundabouts, the merges and the two-way road).

    Some stock classes take no ``config`` (``parking-parked-v0``,
    ``parking-ActionRepeat-v0``) or no ``render_mode`` (``lane-keeping-v0``) in their
    constructor: they are made without it, then configured (the spaces follow at once,
    the road at the next reset) and given the render mode. An env that controls more
    than one vehicle is refused: the controller drives one.
    """
    register_stock_envs()
    config = stock_config(env_id, dynamical, **overrides)
    cls = env_class(env_id)
    controlled = config.get("controlled_vehicles", cls.default_config().get("controlled_vehicles", 1))
    if controlled != 1:  # the intersection-multi-agent ids: one action for several egos
        raise ValueError(f"make_stock_env: {env_id} controls {controlled} vehicles; the controller drives one "
                         "(pass controlled_vehicles=1)")
    kwargs: dict[str, Any] = {}
    if _takes(cls, "config"):
        kwargs["config"] = config
    if render_mode is not None and _takes(cls, "render_mode"):
        kwargs["render_mode"] = render_mode
    with warnings.catch_warnings():
        # torchprobe/roundabout-v0 mirrors highway-env's roundabout-v0, which v1 does not replace
        warnings.filterwarnings("ignore", message=r".*torchprobe/\S+-v\d+ is out of date", category=DeprecationWarning)
        env = gymnasium.make(resolve_id(env_id), **kwargs)
    if "config" not in kwargs:
        env.unwrapped.configure(config)
        env.unwrapped.define_spaces()
    if render_mode is not None and "render_mode" not in kwargs:
        env.unwrapped.render_mode = render_mode
    return env


register_stock_envs()
