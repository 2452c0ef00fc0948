"""The Monte Carlo evaluation's config (``torchprobe eval``), loaded strictly.

Presets: ``configs/eval_lane_change.yaml`` and ``configs/eval_intersection.yaml``;
load with ``load_eval_config(path, ["episodes=20", "planner.iterations=10"])``.

Arms: each planner runs with ``loop.predictor``; with ``predictors`` (two or
more names) each (planner, predictor) pair is one arm, labelled
``planner/predictor``, and every arm runs the same seeds (:attr:`EvalConfig.arms`).

Fields split in two kinds. Those that decide the results (scene, seeds,
planners, predictors, planner, loop, max_steps, metrics) must be identical when a run
folder is resumed. The execution fields in :data:`EXECUTION_FIELDS` (how many
processes, which backend, how episodes are batched, the label) may change
between sessions: an episode's result does not depend on them.
"""
from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping

from ..config import CheckedConfig, ConfigError, PlannerConfig, load_config, to_dict
from ..runner.config import LoopConfig

#: The planner names a run may list (PlannerConfig.name's choices).
PLANNER_NAMES: tuple[str, ...] = typing.get_args(typing.get_type_hints(PlannerConfig)["name"])

#: Fields that may differ between the sessions of one run folder.
# (planner.backend: the native and torch kernels give the same results to rounding, as batching does)
EXECUTION_FIELDS = ("name", "batch_size", "workers", "backend", "ray_address", "dashboard", "video_episodes",
                    "planner.backend")
#: Fields added since run folders were first written, with the value that does
#: what a run without them did: a saved config.yaml lacking one resumes when the
#: new config holds that value (:func:`fields_absent`).
SAME_AS_ABSENT: dict[str, Any] = {"predictors": ()}


@dataclass(frozen=True)
class Arm:
    """One column of the comparison: ``planner`` run with predictor ``predictor``.
    label: ``planner``, or ``planner/predictor`` when two or more predictors are
    compared."""

    planner: str
    predictor: str
    label: str


@dataclass(frozen=True)
class EvalConfig(CheckedConfig):
    """Every (planner, seed) for seeds first_seed .. first_seed + episodes - 1.

    Each planner runs the same seeds, hence the same scenes: the MC env draws its
    spawns and the agents' φ from the seed alone. With ``predictors``, each
    (planner, predictor) is one arm (:attr:`arms`) on those same seeds.
    """

    name: str = ""  # a label; names the run folder when set (else scene, planners, first seed)
    scene: str = "MC"  # scene name (make_env); unknown names fail when the run starts
    episodes: int = 200  # episodes per planner (per arm: planner x predictor)
    first_seed: int = 0  # seeds first_seed .. first_seed + episodes - 1
    planners: tuple[str, ...] = ("cc_mpc", "no_probing", "probing")
    # predictor names compared, each with every planner (arms "planner/predictor"); replaces loop.predictor.
    # (): loop.predictor alone. Names are checked when the run starts (plug-ins: torchprobe --import MODULE)
    predictors: tuple[str, ...] = ()
    planner: PlannerConfig = field(default_factory=PlannerConfig)  # base config; name replaced per planner
    loop: LoopConfig = field(default_factory=LoopConfig)  # predictor, belief, reference (runner/config.py)
    max_steps: int | None = None  # [steps of 0.1 s] per episode; None: the scene's own duration
    batch_size: int = 25  # episodes of one arm stepped together (one batched planner call per step)
    workers: int = 0  # processes; 0: one per CPU core; 1: in this process (no pool, for debugging)
    backend: Literal["local", "ray"] = "local"  # local process pool, or Ray tasks
    ray_address: str | None = None  # Ray cluster to join ("auto", "host:6379"); None: start a local Ray
    metrics: Literal["lane_change", "intersection"] = "lane_change"  # which table to build
    dashboard: bool = True  # TensorBoard dashboard + figures in the run folder at the end
    video_episodes: int = 1  # per arm, the first seeds re-run recorded and rendered (GIF, plots); 0: none

    def check(self, path: str) -> None:
        if not self.scene.strip():
            raise ConfigError(f"{path}.scene: expected a scene name, got {self.scene!r}")
        if self.episodes < 1:
            raise ConfigError(f"{path}.episodes: expected a value >= 1, got {self.episodes}")
        if self.first_seed < 0:
            raise ConfigError(f"{path}.first_seed: expected a value >= 0, got {self.first_seed}")
        if not self.planners:
            raise ConfigError(f"{path}.planners: expected at least one of {list(PLANNER_NAMES)}")
        for i, p in enumerate(self.planners):
            if p not in PLANNER_NAMES:
                hint = difflib.get_close_matches(p, PLANNER_NAMES, n=1)
                extra = f" (did you mean {hint[0]!r}?)" if hint else ""
                raise ConfigError(f"{path}.planners[{i}]: unknown planner {p!r}{extra}; "
                                  f"known: {', '.join(PLANNER_NAMES)}")
        dup = sorted({p for p in self.planners if self.planners.count(p) > 1})
        if dup:
            raise ConfigError(f"{path}.planners: listed more than once: {', '.join(dup)}")
        for i, p in enumerate(self.predictors):
            if not p.strip():
                raise ConfigError(f"{path}.predictors[{i}]: expected a predictor name, got {p!r}")
        dup = sorted({p for p in self.predictors if self.predictors.count(p) > 1})
        if dup:
            raise ConfigError(f"{path}.predictors: listed more than once: {', '.join(dup)}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"{path}.max_steps: expected a value >= 1 or null, got {self.max_steps}")
        if self.video_episodes < 0:
            raise ConfigError(f"{path}.video_episodes: expected a value >= 0, got {self.video_episodes}")
        if self.batch_size < 1:
            raise ConfigError(f"{path}.batch_size: expected a value >= 1, got {self.batch_size}")
        if self.workers < 0:
            raise ConfigError(f"{path}.workers: expected a value >= 0 (0: one per core), got {self.workers}")
        if self.ray_address is not None and not self.ray_address.strip():
            raise ConfigError(f"{path}.ray_address: expected an address or null, got {self.ray_address!r}")
        bad = set(self.name) & set('/\\:*?"<>|')
        if bad or self.name in (".", ".."):
            raise ConfigError(f"{path}.name: {self.name!r} cannot be a folder name "
                              f"(no {' '.join(sorted(bad)) or 'dots only'})")

    # ------------------------------------------------------------------ derived

    @property
    def seeds(self) -> list[int]:
        """The seeds every planner runs, in order."""
        return list(range(self.first_seed, self.first_seed + self.episodes))

    def planner_config(self, name: str) -> PlannerConfig:
        """The base ``planner`` config with its name set to ``name``."""
        return dataclasses.replace(self.planner, name=name)

    @property
    def predictor_names(self) -> tuple[str, ...]:
        """The predictors that run: ``predictors``, else ``(loop.predictor,)``."""
        return self.predictors or (self.loop.predictor,)

    @property
    def compares_predictors(self) -> bool:
        """Two or more predictors: arms are labelled ``planner/predictor``."""
        return len(self.predictors) >= 2

    def arm_label(self, planner: str, predictor: str) -> str:
        """``planner``, or ``planner/predictor`` when predictors are compared."""
        return f"{planner}/{predictor}" if self.compares_predictors else str(planner)

    @property
    def arms(self) -> list[Arm]:
        """Every (planner, predictor), planners in order, each with the predictors in order."""
        return [Arm(p, q, self.arm_label(p, q)) for p in self.planners for q in self.predictor_names]

    def loop_config(self, predictor: str) -> LoopConfig:
        """``loop`` with its predictor set to ``predictor``."""
        return self.loop if predictor == self.loop.predictor else dataclasses.replace(self.loop, predictor=predictor)

    def episode_key(self, planner: str, predictor: str, scene: str, seed: int) -> tuple:
        """The resume key of an episode: (planner, scene, seed) as ever, or with
        ``predictors`` set (planner, predictor, scene, seed)."""
        if self.predictors:
            return (str(planner), str(predictor), str(scene), int(seed))
        return (str(planner), str(scene), int(seed))

    def row_key(self, row: Mapping) -> tuple:
        """:meth:`episode_key` of a result row."""
        return self.episode_key(row["planner"], row.get("predictor"), row["scene"], row["seed"])

    def row_label(self, row: Mapping) -> str:
        """:meth:`arm_label` of a result row (or an EpisodeResult)."""
        get = row.get if isinstance(row, Mapping) else (lambda k: getattr(row, k, None))
        return self.arm_label(str(get("planner")), str(get("predictor")))


def load_eval_config(source: str | Path | Mapping | None = None, overrides: list[str] | None = None) -> EvalConfig:
    """:func:`torchprobe.config.load_config` for :class:`EvalConfig` (YAML path,
    mapping or None for the defaults, then ``KEY=VALUE`` overrides)."""
    return load_config(EvalConfig, source, overrides)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def fields_absent(raw: Any, cfg: EvalConfig, ignore: tuple[str, ...] = EXECUTION_FIELDS
                  ) -> list[tuple[str, Any]]:
    """[(dotted field, value in ``cfg``)] for the fields that a saved, fully
    resolved config mapping ``raw`` does not have: it was written before they
    existed, and loading it fills in today's defaults, which need not be what
    that run used. A field of :data:`SAME_AS_ABSENT` holding its value there is
    not listed: it does what the older run did."""
    have = _flatten(raw if isinstance(raw, dict) else {})

    def present(key: str) -> bool:
        # or a saved leaf above it (a sub-config saved as None: config_differences reports that)
        parts = key.split(".")
        return any(".".join(parts[:i]) in have for i in range(1, len(parts) + 1))

    def same_as_absent(key: str, value: Any) -> bool:
        return key in SAME_AS_ABSENT and _plain(value) == _plain(SAME_AS_ABSENT[key])
    return sorted((k, v) for k, v in _flatten(to_dict(cfg)).items()
                  if not _ignored(k, ignore) and not present(k) and not same_as_absent(k, v))


def _ignored(key: str, ignore: tuple[str, ...]) -> bool:
    """``key`` (dotted) is one of ``ignore``'s fields, or under one of them."""
    parts = key.split(".")
    return any(".".join(parts[:i]) in ignore for i in range(1, len(parts) + 1))


def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, (list, tuple)) else v


def config_differences(saved: EvalConfig, new: EvalConfig, ignore: tuple[str, ...] = EXECUTION_FIELDS
                       ) -> list[tuple[str, Any, Any]]:
    """[(dotted field, saved value, new value)] where the two configs differ,
    leaving out the ``ignore`` fields (dotted names, each with the fields under it)."""
    a, b = _flatten(to_dict(saved)), _flatten(to_dict(new))
    out = []
    for k in sorted(set(a) | set(b)):
        if _ignored(k, ignore):
            continue
        if a.get(k) != b.get(k):
            out.append((k, a.get(k), b.get(k)))
    return out
