"""Closed-loop evaluation in highway-env: env -> observe -> predictor -> belief
update -> planner -> env, batched over episodes (one planner call per step).

``run_episodes("A.2", PlannerConfig(name="probing"), seeds=[0, 1])`` returns one
:class:`EpisodeResult` per seed (``to_dict()`` for a JSON results line).
"""
from .belief_update import (BeliefStep, agent_reference, belief_log_likelihood, executed_ego_path, initial_belief,
                            update_belief)
from .config import LoopConfig
from .closed_loop import ClosedLoop, run_episodes, take_rows, to_observation
from .metrics import EpisodeResult, episode_metrics, jerk_metrics, merge_gaps
from .pipeline import PlanningPipeline, PlanStep, Prediction, RowState
from .reference import ReferenceConfig, build_reference, candidate_costs, gap_references, gap_slots, lane_reference

__all__ = [
    "BeliefStep", "ClosedLoop", "EpisodeResult", "LoopConfig", "PlanStep", "PlanningPipeline", "Prediction",
    "ReferenceConfig", "RowState", "candidate_costs", "agent_reference", "belief_log_likelihood",
    "build_reference", "episode_metrics", "executed_ego_path", "gap_references", "gap_slots", "initial_belief",
    "jerk_metrics", "lane_reference", "merge_gaps", "run_episodes", "take_rows", "to_observation", "update_belief",
]
