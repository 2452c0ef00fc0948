"""Strict config loading (unknown keys, types, ranges, literals, overrides, round trip) and the CLI."""
from __future__ import annotations

import dataclasses

import pytest
import yaml

from torchprobe.cli import main
from torchprobe.config import (BeliefConfig, ConfigError, DemoConfig, InfoConfig, ObjectiveConfig, PlannerConfig,
                               RiskConfig, from_dict, load_config, to_dict)


def test_defaults():
    cfg = load_config(DemoConfig)
    assert cfg == DemoConfig()
    assert cfg.objective.info.tau_scale == "per_mode" and cfg.objective.info.tau == 1.5


def test_mapping_and_yaml_file_equal(tmp_path):
    data = {"seed": 3, "objective": {"alpha3": 0.0, "risk": {"alpha": 0.5}, "utility": {"q": [1, 2, 3, 4]}},
            "belief": {"num_particles": 50}}
    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(data))
    a = load_config(DemoConfig, data)
    b = load_config(DemoConfig, p)
    c = load_config(DemoConfig, str(p))
    assert a == b == c
    assert a.seed == 3 and a.objective.alpha3 == 0.0 and a.objective.risk.alpha == 0.5
    assert a.objective.utility.q == (1.0, 2.0, 3.0, 4.0) and isinstance(a.objective.utility.q[0], float)
    assert a.belief.num_particles == 50
    assert a.objective.barrier == ObjectiveConfig().barrier  # untouched sections keep defaults


def test_mapping_not_mutated():
    data = {"objective": {"alpha3": 0.2}}
    load_config(DemoConfig, data, ["objective.alpha3=0"])
    assert data == {"objective": {"alpha3": 0.2}}


def test_empty_yaml_file_gives_defaults(tmp_path):
    p = tmp_path / "empty.yaml"
    p.write_text("")
    assert load_config(DemoConfig, p) == DemoConfig()


def test_top_level_not_a_mapping(tmp_path):
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(DemoConfig, p)


@pytest.mark.parametrize("data,key,hint", [
    ({"objective": {"alpah3": 0.0}}, "objective.alpah3", "alpha3"),
    ({"objective": {"risk": {"alhpa": 1.0}}}, "objective.risk.alhpa", "alpha"),
    ({"objectve": {}}, "objectve", "objective"),
    ({"belief": {"num_particle": 10}}, "belief.num_particle", "num_particles"),
])
def test_unknown_key_did_you_mean(data, key, hint):
    with pytest.raises(ConfigError, match="unknown key") as ei:
        load_config(DemoConfig, data)
    msg = str(ei.value)
    assert key in msg
    assert f"did you mean {hint!r}" in msg


def test_unknown_key_without_close_match_lists_known_keys():
    with pytest.raises(ConfigError, match="unknown key") as ei:
        load_config(DemoConfig, {"zzzzzz": 1})
    assert "did you mean" not in str(ei.value) and "objective" in str(ei.value)


def test_config_error_is_value_error():
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize("data,field", [
    ({"seed": "zero"}, "seed"),
    ({"seed": 1.5}, "seed"),
    ({"seed": True}, "seed"),
    ({"objective": {"alpha1": "big"}}, "objective.alpha1"),
    ({"objective": {"alpha1": True}}, "objective.alpha1"),
    ({"objective": {"horizon": 2.5}}, "objective.horizon"),
    ({"objective": {"utility": {"q": [1, 2, 3]}}}, "objective.utility.q"),
    ({"objective": {"utility": {"q": 1.0}}}, "objective.utility.q"),
    ({"objective": {"utility": {"r": [1, "x"]}}}, "objective.utility.r[1]"),
    ({"objective": {"risk": 3}}, "objective.risk"),
    ({"device": 0}, "device"),
])
def test_wrong_type(data, field):
    with pytest.raises(ConfigError) as ei:
        load_config(DemoConfig, data)
    assert field in str(ei.value)


@pytest.mark.parametrize("data,field", [
    ({"objective": {"risk": {"alpha": -0.1}}}, "objective.risk.alpha"),
    ({"objective": {"risk": {"alpha": 0}}}, "objective.risk.alpha"),
    ({"objective": {"alpha1": -1}}, "objective.alpha1"),
    ({"objective": {"alpha3": -0.5}}, "objective.alpha3"),
    ({"objective": {"dt": 0}}, "objective.dt"),
    ({"objective": {"horizon": 0}}, "objective.horizon"),
    ({"objective": {"barrier": {"beta": -1}}}, "objective.barrier.beta"),
    ({"objective": {"info": {"tau": 0}}}, "objective.info.tau"),
    ({"objective": {"utility": {"q": [1, -1, 1, 1]}}}, "objective.utility.q[1]"),
    ({"objective": {"risk": {"alpha": float("nan")}}}, "objective.risk.alpha"),
    ({"belief": {"resample_threshold": 1.5}}, "belief.resample_threshold"),
    ({"belief": {"num_particles": 0}}, "belief.num_particles"),
    ({"belief": {"prior_std": [0.1, 0.0, 0.1]}}, "belief.prior_std[1]"),
    ({"belief": {"jitter_std": -0.01}}, "belief.jitter_std"),
    ({"belief": {"switch_rate": 1.0}}, "belief.switch_rate"),
    ({"belief": {"switch_rate": -0.1}}, "belief.switch_rate"),
    ({"belief": {"phi_bounds": [1.0, 0.0]}}, "belief.phi_bounds"),
    ({"belief": {"leader_gap": -1.0}}, "belief.leader_gap"),
    ({"belief": {"observation_accelerations": [0.0, 0.0]}}, "belief.observation_accelerations"),
    ({"belief": {"observation_accelerations": [0.5]}}, "belief.observation_accelerations"),
    ({"belief": {"observation_speed_sigma": 0.0}}, "belief.observation_speed_sigma"),
    ({"belief": {"prior_mean": [0.35, 1.2, 0.25]}}, "belief.prior_mean[1]"),
    ({"belief": {"prior": "types", "num_particles": 99}}, "belief.num_particles"),
    ({"belief": {"type_probs": [0.5, 0.6]}}, "belief.type_probs"),
    ({"belief": {"type_probs": [1.0]}}, "belief.type_probs"),
    ({"belief": {"type_means": [[0.5, 0.3, 1.3], [0.2, 0.6, 0.2]]}}, "belief.type_means[0]"),
    ({"belief": {"type_std": 0.0}}, "belief.type_std"),
    ({"belief": {"driver_rationality": 0.0}}, "belief.driver_rationality"),
    ({"belief": {"driver": {"horizon": 0.25}}}, "belief.driver"),
    ({"belief": {"observation": "drivers"}}, "belief.observation"),
])
def test_out_of_range(data, field):
    with pytest.raises(ConfigError) as ei:
        load_config(DemoConfig, data)
    assert field in str(ei.value)


@pytest.mark.parametrize("betas", [[0.9, 1.0], [-0.1, 0.999], [0.9]])
def test_adam_rates_out_of_range(betas):
    with pytest.raises(ConfigError, match=r"\.betas: expected .*got") as ei:
        load_config(PlannerConfig, {"betas": betas})
    assert str(betas) in str(ei.value)


@pytest.mark.parametrize("data,field,hint", [
    ({"dtype": "float16"}, "dtype", "float64"),
    ({"objective": {"info": {"tau_scale": "per-mode"}}}, "objective.info.tau_scale", "per_mode"),
    ({"objective": {"info": {"variant": "expectd"}}}, "objective.info.variant", "expected"),
    ({"objective": {"risk": {"about": "planned"}}}, "objective.risk.about", "plan"),
    ({"belief": {"mode_prior": "uniformly"}}, "belief.mode_prior", "uniform"),
    ({"belief": {"observation": "speed-modes"}}, "belief.observation", "speed_modes"),
])
def test_bad_literal(data, field, hint):
    with pytest.raises(ConfigError, match="expected one of") as ei:
        load_config(DemoConfig, data)
    assert field in str(ei.value) and hint in str(ei.value)


def test_overrides():
    cfg = load_config(DemoConfig, None, ["objective.alpha3=0", "objective.info.tau_scale=raw",
                                         "objective.utility.q=[2, 2, 1, 1]", "belief.num_particles=7",
                                         "dtype=float64"])
    assert cfg.objective.alpha3 == 0.0 and isinstance(cfg.objective.alpha3, float)
    assert cfg.objective.info.tau_scale == "raw"
    assert cfg.objective.utility.q == (2.0, 2.0, 1.0, 1.0)
    assert cfg.belief.num_particles == 7 and cfg.dtype == "float64"
    # overrides win over the file/mapping
    cfg2 = load_config(DemoConfig, {"objective": {"alpha3": 0.5}}, ["objective.alpha3=0"])
    assert cfg2.objective.alpha3 == 0.0


@pytest.mark.parametrize("override,match", [
    ("objective.alpah3=0", "alpah3"),
    ("objective.alpha3", "KEY=VALUE"),
    ("seed.sub=1", "seed"),
    ("objective.risk.alpha=-1", "objective.risk.alpha"),
])
def test_bad_overrides(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(DemoConfig, None, [override])


@pytest.mark.parametrize("cfg", [
    DemoConfig(),
    DemoConfig(seed=5, dtype="float64", objective=ObjectiveConfig(alpha3=0.0, horizon=10,
               risk=RiskConfig(alpha=1.0, about="reference"), info=InfoConfig(tau=5.0, tau_scale="raw",
               variant="expected")), belief=BeliefConfig(num_particles=33, prior_mean=(0.1, 0.2, 0.3))),
])
def test_round_trip(cfg, tmp_path):
    d = to_dict(cfg)
    assert load_config(DemoConfig, d) == cfg
    p = tmp_path / "rt.yaml"
    p.write_text(yaml.safe_dump(d))
    assert load_config(DemoConfig, p) == cfg
    assert isinstance(d["objective"]["utility"]["q"], list)


def test_from_dict_sub_config():
    oc = from_dict(ObjectiveConfig, {"alpha2": 0.0})
    assert oc.alpha2 == 0.0 and oc.alpha1 == ObjectiveConfig().alpha1
    assert dataclasses.is_dataclass(oc)


def test_configs_are_frozen():
    cfg = DemoConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1  # type: ignore[misc]


# --------------------------------------------------------------------------- CLI smoke


def test_cli_demo_prints_terms(capsys):
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    for name in ("utility", "safety", "information", "total"):
        assert name in out
    assert "lowest total cost" in out


def test_cli_demo_no_probing_omits_information(capsys):
    assert main(["demo", "--set", "objective.alpha3=0"]) == 0
    out = capsys.readouterr().out
    assert "utility" in out and "safety" in out and "information (x" not in out


def test_cli_demo_bad_key_exit_2(capsys):
    assert main(["demo", "--set", "objective.alpah3=0"]) == 2
    err = capsys.readouterr().err
    assert "objective.alpah3" in err and "alpha3" in err


def test_cli_print_config_round_trips(capsys, tmp_path):
    assert main(["demo", "--print-config", "--set", "belief.num_particles=12"]) == 0
    text = capsys.readouterr().out
    p = tmp_path / "printed.yaml"
    p.write_text(text)
    cfg = load_config(DemoConfig, p)
    assert cfg.belief.num_particles == 12
    assert cfg == load_config(DemoConfig, None, ["belief.num_particles=12"])


def test_cli_config_file(capsys, tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("objective:\n  alpha3: 0.0\n")
    assert main(["demo", "--config", str(p)]) == 0
    assert "information (x" not in capsys.readouterr().out


def test_cli_no_command_returns_2(capsys):
    assert main([]) == 2


def test_table1_preset_loads_and_its_cutoff_never_fires():
    """configs/table1.yaml is the paper's Table I; its raw τ = 5 cannot be exceeded (r <= 2)."""
    from pathlib import Path

    from torchprobe.config import PlannerConfig

    path = Path(__file__).resolve().parents[1] / "configs" / "table1.yaml"
    cfg = load_config(PlannerConfig, path)
    oc = cfg.objective
    assert (oc.alpha1, oc.alpha2, oc.alpha3, oc.barrier.L, oc.barrier.beta) == (0.9, 0.9, 0.1, 4.0, 0.02)
    assert oc.info.tau == 5.0 and oc.info.tau_scale == "raw"
    assert oc.info.tau > 2.0  # r = p_k (1 + exp(-αW)) <= 2 p_k <= 2


@pytest.mark.parametrize("text", ["1e-3", "1.0e-3", "0.001"])
def test_exponent_floats_accepted(text, tmp_path):
    """'1e-3' is a number to any user (and in YAML 1.2), though PyYAML's YAML 1.1
    resolver reads it as a string; in a file and in an override it must load as 0.001."""
    cfg = load_config(DemoConfig, None, [f"objective.risk.alpha={text}"])
    assert cfg.objective.risk.alpha == pytest.approx(1e-3)
    p = tmp_path / "e.yaml"
    p.write_text(f"objective:\n  risk:\n    alpha: {text}\n")
    assert load_config(DemoConfig, p).objective.risk.alpha == pytest.approx(1e-3)
