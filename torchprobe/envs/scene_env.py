"""What the torchprobe scenes share: one highway-env ``AbstractEnv`` base whose
config is a frozen scene dataclass (``config["scene"]``).

A scene class sets :attr:`SceneEnv.scene_class` (the dataclass, with ``from_dict``
and the fields used by :meth:`SceneEnv._sync`), :meth:`SceneEnv.make_scene`
(preset name -> config), :attr:`SceneEnv.observation_class` and, if it
likes, :attr:`SceneEnv.centering`; the highway-env keys that follow from the
scene (frequencies, action, duration, screen) are derived here and may not be
set directly, and the ego's (acceleration, yaw rate) map onto highway-env's
action here, for every scene alike.
"""
from __future__ import annotations

from typing import Any, Mapping, Optional

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.vehicle.kinematics import Vehicle

from ..config import ConfigError


class SceneEnv(AbstractEnv):
    """Base of the torchprobe scenes (see the module docstring)."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    #: Highway-env config keys that the scene config sets and a user dict may not.
    _DERIVED_KEYS = ("simulation_frequency", "policy_frequency", "action", "duration", "observation",
                     "screen_width", "screen_height", "scaling", "show_trajectories", "offroad_terminal")

    scene_class: type = type(None)  # the frozen scene config dataclass
    observation_class: type = type(None)  # an ObservationType taking the env
    centering: tuple[float, float] = (0.5, 0.5)  # where the ego is drawn on screen

    @classmethod
    def make_scene(cls, name: str):
        """The scene config of a preset name."""
        raise NotImplementedError

    # ---------------------------------------------------------------- configuration

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({"scene": cls.scene_class(), "render_agent": True})
        cls._sync(config)
        return config

    @classmethod
    def _sync(cls, config: dict) -> None:
        """Write the highway-env keys that follow from the scene config."""
        scene = config["scene"]
        config.update({
            "simulation_frequency": scene.simulation_frequency,
            "policy_frequency": scene.policy_frequency,
            "duration": scene.duration,
            "observation": {"type": "torchprobe_states"},
            "action": {"type": "ContinuousAction",
                       "acceleration_range": tuple(scene.ego_acceleration_range),
                       "steering_range": tuple(scene.ego_steering_range),
                       "speed_range": tuple(scene.ego_speed_range),
                       "longitudinal": True, "lateral": True, "dynamical": False, "clip": True},
            "screen_width": scene.screen_width,
            "screen_height": scene.screen_height,
            "scaling": scene.scaling,
            "centering_position": list(cls.centering),
            "show_trajectories": scene.show_trajectories,
            "offroad_terminal": scene.offroad_terminal,
        })

    def configure(self, config: Any) -> None:
        name, scene_cls = type(self).__name__, self.scene_class
        if config is None:
            config = {}
        elif isinstance(config, (scene_cls, str)):
            config = {"scene": config}
        else:
            config = dict(config)
        bad = [k for k in self._DERIVED_KEYS if k in config]
        if bad:
            raise ConfigError(f"{name}: set {bad} through the {scene_cls.__name__} ('scene'), not directly")
        if "scene" in config:
            scene = config["scene"]
            if isinstance(scene, str):
                scene = self.make_scene(scene)
            elif isinstance(scene, Mapping):
                scene = scene_cls.from_dict(scene)
            elif not isinstance(scene, scene_cls):
                raise ConfigError(f"{name}: 'scene' must be a {scene_cls.__name__}, name or dict, got {type(scene)}")
            config["scene"] = scene
        super().configure(config)
        self._sync(self.config)

    @property
    def scene(self):
        """The scene config in force."""
        return self.config["scene"]

    def update_metadata(self, video_real_time_ratio: int = 2) -> None:
        # AbstractEnv writes render_fps into the class-level dict shared by every
        # highway-env scene; keep a per-instance copy instead.
        frames = self.config["simulation_frequency"] if self._record_video_wrapper else self.config["policy_frequency"]
        self.metadata = {**type(self).metadata, "render_fps": video_real_time_ratio * frames}

    def define_spaces(self) -> None:
        self.observation_type = self.observation_class(self)
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    # ---------------------------------------------------------------- episode

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        if seed is None and not self._seeded:
            seed = self.scene.seed  # None: gymnasium draws one from entropy
        if seed is not None:
            self._seeded = True
        return super().reset(seed=seed, options=options)

    @property
    def ego(self) -> Vehicle:
        return self.vehicle

    # the scenario interface the closed loop uses: what the ego follows, when it is done

    def route_polyline(self, spacing: float = 1.0) -> Optional[np.ndarray]:
        """(P, 2) the ego's route to follow (scenes with a route), or None: the ego
        merges into ``target_lane_index`` instead (lane-change scenes)."""
        return None

    def route_stop(self) -> Optional[float]:
        """[m] Arc length along :meth:`route_polyline` where the ego's centre stands
        with its front bumper on the route's stop line (the edge of a crossing), or
        None: the route has none (:func:`torchprobe.runner.route.route_reference`)."""
        return None

    def goal_reached(self, info: dict) -> bool:
        """Whether ``info`` (of reset / step) says the ego has reached its goal."""
        raise NotImplementedError

    def type_threshold(self) -> Optional[float]:
        """The φ₂ that separates defensive from aggressive drivers (for the belief's
        P(defensive), :mod:`torchprobe.runner.estimation`), or None: the scene's
        drivers have no types."""
        return None

    def action_from_controls(self, acceleration: float, yaw_rate: float) -> np.ndarray:
        """The normalised action that gives the ego this acceleration [m/s²] and yaw rate [rad/s].

        Inverts the kinematic bicycle at the ego's current speed,
        ψ̇ = v sin β / (L/2), tan δ = 2 tan β, and the linear maps onto the
        action ranges; values out of range are clipped. At standstill the yaw
        rate cannot be produced and the steering is 0.
        """
        cfg = self.scene
        v = max(float(self.vehicle.speed), 0.0)
        if v < 1e-6:
            delta = 0.0
        else:
            sin_beta = np.clip(yaw_rate * 0.5 * self.vehicle.LENGTH / v, -1.0, 1.0)
            delta = float(np.arctan(2.0 * np.tan(np.arcsin(sin_beta))))
        a_lo, a_hi = cfg.ego_acceleration_range
        d_lo, d_hi = cfg.ego_steering_range
        act = np.array([2.0 * (acceleration - a_lo) / (a_hi - a_lo) - 1.0,
                        2.0 * (delta - d_lo) / (d_hi - d_lo) - 1.0])
        return np.clip(act, -1.0, 1.0).astype(np.float32)
