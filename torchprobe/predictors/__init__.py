"""Predictors: observed scene -> Gaussian mixture, one file each, found by name in ``PREDICTORS``.

``make_predictor("glk")``, ``make_predictor("glk_speed")``, ``make_predictor("constant_velocity", num_modes=1)``,
``make_predictor("external", model=net)``; register your own with
``@register_predictor("mine")`` on a :class:`Predictor` subclass.

Plug-ins: a name not registered is looked up among the installed entry
points of the group ``torchprobe.predictors`` (``stand_still = "mypkg.mod"``;
the entry point's name is the predictor's, and loading it must register it), see
:func:`find_predictor`; ``torchprobe --import MODULE`` imports a module first.
"""
import functools as _functools
import importlib.util as _ilu

from .adapter import ExternalConfig, ExternalModelAdapter, sanitize_observation, trajectories_to_mixture
from . import base as _base
from .base import (PREDICTORS, HistoryCheck, Predictor, PredictorConfig, PredictorOutput, build_config,
                   check_history, fallback_prediction, register_predictor)
from .constant_velocity import ConstantVelocityConfig, ConstantVelocityPredictor, constant_velocity_gaussian
from .glk import GLKConfig, GLKPredictor, GLKState, fuse_gaussians
from .speed_modes import SpeedModesConfig, SpeedModesPredictor, SpeedModesState
from .lanes import Projection, Segments, interpolate_polyline, polyline_length, project_to_polyline, segments

# Implementations added beside these register themselves on import; the learned
# predictor is imported when its file is present (errors inside it still raise).
if _ilu.find_spec(__name__ + ".learned") is not None:
    from . import learned  # noqa: F401


def find_predictor(name: str) -> bool:
    """Whether a predictor ``name`` is registered, after loading the entry point of
    that name in the group ``torchprobe.predictors`` where it is not yet.
    Raises :class:`~torchprobe.registry.PluginError` where that entry point cannot
    be loaded or registers nothing under ``name``."""
    from ..registry import PREDICTOR_GROUP, load_entry_point

    return load_entry_point(PREDICTORS, PREDICTOR_GROUP, str(name), "predictor", register_predictor)


@_functools.wraps(_base.make_predictor)
def make_predictor(name: str, **kwargs) -> Predictor:
    find_predictor(name)  # a plug-in's entry point, where the name is not registered yet
    return _base.make_predictor(name, **kwargs)


__all__ = [
    "PREDICTORS", "ConstantVelocityConfig", "ConstantVelocityPredictor", "ExternalConfig", "ExternalModelAdapter",
    "GLKConfig", "GLKPredictor", "GLKState", "HistoryCheck", "Predictor", "PredictorConfig", "PredictorOutput",
    "Projection", "Segments", "build_config", "check_history", "constant_velocity_gaussian", "fallback_prediction",
    "find_predictor", "fuse_gaussians", "interpolate_polyline", "make_predictor", "polyline_length", "project_to_polyline",
    "register_predictor", "sanitize_observation", "segments", "SpeedModesConfig", "SpeedModesPredictor",
    "SpeedModesState", "trajectories_to_mixture",
]
