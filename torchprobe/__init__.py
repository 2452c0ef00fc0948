"""torchprobe: batched motion planning under multimodal predictions with active probing.

Shape letters: B scenes, N agents, K modes, T steps, M particles, D behaviour
dims, S = 4 ego state, U = 2 controls. See README "Shapes".
"""
from .barrier import barrier_cost, barrier_terms, mahalanobis, precision_2x2
from .behaviour import boltzmann_log_likelihood, distance_feature, reward_features, saturate
from .belief import (effective_sample_size, init_belief, observation_log_likelihood, posterior_mean_cov, rejuvenate,
                     reweight, systematic_resample)
from .config import (BarrierConfig, BehaviourConfig, BeliefConfig, ConfigError, InfoConfig, ObjectiveConfig,
                     RiskConfig, UtilityConfig, load_config)
from .costs import COST_TERMS, CostTerm, register_cost_term
from .dynamics import rollout
from .information import agent_info, expected_info_gain, info_gain, risk_cutoff_mask
from .objective import Objective, ObjectiveValue
from .observation import AgentLanes, SceneObservation
from .risk import ego_covariance, mode_risk
from .scene import PreparedScene, prepare_scene
from .tracking import utility_cost
from .types import AgentReference, EgoState, GaussianMixture, ParticleBelief, Plan
from .wasserstein import bures_sq, wasserstein2

from .predictors import PREDICTORS, Predictor, make_predictor, register_predictor

__version__ = "0.1.0"

__all__ = [
    "AgentLanes", "AgentReference", "BarrierConfig", "BehaviourConfig", "BeliefConfig", "COST_TERMS", "ConfigError", "CostTerm",
    "EgoState", "GaussianMixture", "InfoConfig", "Objective", "ObjectiveConfig", "ObjectiveValue", "PREDICTORS", "ParticleBelief",
    "Plan", "Predictor", "PreparedScene", "RiskConfig", "SceneObservation", "UtilityConfig", "agent_info", "barrier_cost", "barrier_terms",
    "boltzmann_log_likelihood", "bures_sq", "distance_feature", "effective_sample_size", "ego_covariance",
    "expected_info_gain", "info_gain", "init_belief", "load_config", "mahalanobis", "make_predictor", "mode_risk",
    "observation_log_likelihood", "posterior_mean_cov", "precision_2x2", "prepare_scene", "register_cost_term", "register_predictor",
    "reward_features", "rejuvenate", "reweight", "risk_cutoff_mask", "rollout", "saturate", "systematic_resample",
    "utility_cost", "wasserstein2",
]
