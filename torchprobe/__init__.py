"""torchprobe: batched motion planning under multimodal predictions with active probing.

Shape letters: B scenes, N agents, K modes, T steps, M particles, D behaviour
dims, S = 4 ego state, U = 2 controls. See docs/shapes.md.

The names below are imported on first use (PEP 562), so that ``import
torchprobe.cli`` (the ``torchprobe`` command, ``--help``) does not import torch.
"""
import importlib as _importlib

__version__ = "0.1.0"

#: public name -> the submodule that defines it
_EXPORTS = {
    **dict.fromkeys(["barrier_cost", "barrier_terms", "mahalanobis", "precision_2x2"], ".barrier"),
    **dict.fromkeys(["boltzmann_log_likelihood", "distance_feature", "reward_features", "saturate"], ".behaviour"),
    **dict.fromkeys(["effective_sample_size", "init_belief", "observation_log_likelihood", "posterior_mean_cov",
                     "rejuvenate", "reweight", "systematic_resample"], ".belief"),
    **dict.fromkeys(["BarrierConfig", "BehaviourConfig", "BeliefConfig", "ConfigError", "InfoConfig",
                     "ObjectiveConfig", "RiskConfig", "UtilityConfig", "load_config"], ".config"),
    **dict.fromkeys(["COST_TERMS", "CostTerm", "register_cost_term"], ".costs"),
    "rollout": ".dynamics",
    **dict.fromkeys(["agent_info", "expected_info_gain", "info_gain", "risk_cutoff_mask"], ".information"),
    **dict.fromkeys(["Objective", "ObjectiveValue"], ".objective"),
    **dict.fromkeys(["AgentLanes", "SceneObservation"], ".observation"),
    **dict.fromkeys(["ego_covariance", "mode_risk"], ".risk"),
    **dict.fromkeys(["PreparedScene", "prepare_scene"], ".scene"),
    "utility_cost": ".tracking",
    **dict.fromkeys(["AgentReference", "EgoState", "GaussianMixture", "ParticleBelief", "Plan"], ".types"),
    **dict.fromkeys(["bures_sq", "wasserstein2"], ".wasserstein"),
    **dict.fromkeys(["PREDICTORS", "Predictor", "make_predictor", "register_predictor"], ".predictors"),
}

__all__ = sorted(_EXPORTS, key=str.lower)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        try:  # a submodule, e.g. torchprobe.predictors after a bare `import torchprobe`
            return _importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(_importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
