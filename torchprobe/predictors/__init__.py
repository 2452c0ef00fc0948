"""Predictors: observed scene -> Gaussian mixture, one file each, found by name in ``PREDICTORS``.

``make_predictor("glk")``, ``make_predictor("glk_speed")``, ``make_predictor("constant_velocity", num_modes=1)``,
``make_predictor("external", model=net)``; register your own with
``@register_predictor("mine")`` on a :class:`Predictor` subclass.
"""
import importlib.util as _ilu

from .adapter import ExternalConfig, ExternalModelAdapter, sanitize_observation, trajectories_to_mixture
from .base import (PREDICTORS, HistoryCheck, Predictor, PredictorConfig, PredictorOutput, build_config,
                   check_history, fallback_prediction, make_predictor, register_predictor)
from .constant_velocity import ConstantVelocityConfig, ConstantVelocityPredictor, constant_velocity_gaussian
from .glk import GLKConfig, GLKPredictor, GLKState, fuse_gaussians
from .speed_modes import SpeedModesConfig, SpeedModesPredictor, SpeedModesState
from .lanes import Projection, Segments, interpolate_polyline, polyline_length, project_to_polyline, segments

# Implementations added beside these register themselves on import; the learned
# predictor is imported when its file is present (errors inside it still raise).
if _ilu.find_spec(__name__ + ".learned") is not None:
    from . import learned  # noqa: F401

__all__ = [
    "PREDICTORS", "ConstantVelocityConfig", "ConstantVelocityPredictor", "ExternalConfig", "ExternalModelAdapter",
    "GLKConfig", "GLKPredictor", "GLKState", "HistoryCheck", "Predictor", "PredictorConfig", "PredictorOutput",
    "Projection", "Segments", "build_config", "check_history", "constant_velocity_gaussian", "fallback_prediction",
    "fuse_gaussians", "interpolate_polyline", "make_predictor", "polyline_length", "project_to_polyline",
    "register_predictor", "sanitize_observation", "segments", "SpeedModesConfig", "SpeedModesPredictor",
    "SpeedModesState", "trajectories_to_mixture",
]
