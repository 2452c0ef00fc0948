"""Batched Adam MPC planners: ``probing``, ``no_probing`` and ``cc_mpc`` share one
code path and differ only in their configuration (see ``PLANNER_NAMES``)."""
from .adam import PlanDiagnostics, Planner, PlanResult, build_objective
from .fallback import Escape, braking_plan, constant_plan, escape_plan, fallback_accels, steered_yaw
from .guesses import initial_guesses, reference_controls, shift_controls
from .squash import squash, unsquash

#: The planners a config can name.
PLANNER_NAMES = ("probing", "no_probing", "cc_mpc")

__all__ = ["PLANNER_NAMES", "Escape", "PlanDiagnostics", "PlanResult", "Planner", "braking_plan", "build_objective",
           "constant_plan", "escape_plan", "fallback_accels", "initial_guesses", "reference_controls", "shift_controls",
           "squash", "steered_yaw", "unsquash"]
