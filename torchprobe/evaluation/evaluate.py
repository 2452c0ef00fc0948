"""The Monte Carlo evaluation engine: planners x seeds, resumable, in parallel.

``run_evaluation(cfg, out_dir)`` runs every (planner, seed) of an
:class:`~torchprobe.evaluation.config.EvalConfig` (every (planner, predictor,
seed) where it lists ``predictors``: one arm per pair) that its run folder does
not hold yet, and rebuilds the tables from everything it holds::

    runs/<scene>__<planners>__<first_seed>__<time>/   (or the out_dir you pass)
        config.yaml     the fully resolved EvalConfig
        results.jsonl   one episode per line (EpisodeResult.to_dict), in finishing order
        table.md        the paper-style table (evaluation.table.summarize), Markdown
        table.csv       the same in long format
        summary.json    table, episode counts and the timing split

How the work runs:

- Work list: every (planner, seed) for seeds first_seed .. first_seed+episodes-1,
  so every planner sees the same scenes. Episodes already in ``results.jsonl``
  are skipped (key: planner, scene, seed; with ``predictors`` planner,
  predictor, scene, seed, see :meth:`EvalConfig.episode_key`).
- The rest is cut into chunks of at most ``batch_size`` seeds of one arm,
  ordered by seed block first, so an interrupted run holds roughly the same
  seeds for every planner. A chunk is one ``run_episodes`` call (one batched
  planner call per control step) in a worker with one torch thread.
- Workers only return result dicts; this process appends each chunk to the
  store as soon as it finishes (fsync'd). Killing the evaluation loses only the
  chunks in flight; running it again on the same folder resumes.
- Backends: "local" (a spawn ProcessPoolExecutor; ``workers=1`` runs in this
  process, for debugging) or "ray" (:mod:`.ray_backend`).
- Plug-ins: each chunk carries the modules a worker imports before it runs
  (:func:`worker_imports`: those of ``torchprobe --import`` and the modules of
  plug-in predictors), so a predictor registered by a plug-in exists there too.
- Ctrl-C (SIGINT): no new chunks, the store stays consistent, and
  :class:`EvalInterrupted` (a KeyboardInterrupt) says how to resume.

Timing: each result row carries the totals of the batch it ran in (``batch_id``,
``timing`` in seconds per stage). :func:`timing_summary` adds each batch once
and splits the workers' time into simulation (sim_s + observe_s), prediction,
belief and planning.
"""
from __future__ import annotations

import concurrent.futures as cf
import contextlib
import functools
import json
import math
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import yaml

from ..config import ConfigError, PlannerConfig, read_yaml_file, to_dict
from ..runner.config import LoopConfig
from .config import EXECUTION_FIELDS, EvalConfig, config_differences, fields_absent, load_eval_config
from .store import ResultStore, episode_key

#: Row fields that depend on the machine and the batching, not on the episode.
TIMING_FIELDS = ("planner_ms", "wall_s", "batch_id", "timing")
#: Stages of ClosedLoop's per-batch ``timing`` -> the split reported here.
STAGE_GROUPS = {"simulation": ("sim_s", "observe_s"), "prediction": ("predict_s",), "belief": ("belief_s",),
                "planning": ("plan_s",)}


def strip_timing(row: dict) -> dict:
    """The row without :data:`TIMING_FIELDS` (what ``to_dict(timing=False)`` gives):
    equal for equal episodes, whatever worker or batch ran them."""
    return {k: v for k, v in row.items() if k not in TIMING_FIELDS}


# --------------------------------------------------------------------------- work units


def row_key(row: dict, by_predictor: bool = False) -> tuple:
    """The resume key of a result row: :func:`~.store.episode_key` (planner,
    scene, seed), or with ``by_predictor`` (planner, predictor, scene, seed)."""
    if by_predictor:
        return (str(row["planner"]), str(row.get("predictor")), str(row["scene"]), int(row["seed"]))
    return episode_key(row)


def open_store(cfg: EvalConfig, path: Path) -> ResultStore:
    """The run folder's store: keyed as :meth:`EvalConfig.episode_key` keys it."""
    return ResultStore(path, key=functools.partial(row_key, by_predictor=True) if cfg.predictors else None)


@dataclass(frozen=True)
class Chunk:
    """Up to ``batch_size`` episodes of one arm (planner and ``loop.predictor``), run
    together in one worker.

    Picklable (sent to worker processes and Ray tasks as is). ``imports``: plug-in
    modules (names or .py paths, see :func:`torchprobe.registry.import_plugin`)
    the worker imports first. ``by_predictor``: its episodes are keyed with their
    predictor (the config lists ``predictors``).
    """

    scene: str
    planner_cfg: PlannerConfig
    loop: LoopConfig
    seeds: tuple[int, ...]
    max_steps: Optional[int]
    imports: tuple[str, ...] = ()
    by_predictor: bool = False

    @property
    def planner(self) -> str:
        return self.planner_cfg.name

    @property
    def predictor(self) -> str:
        return self.loop.predictor

    @property
    def what(self) -> str:
        """"planner P" or "planner P, predictor Q", for messages."""
        return f"planner {self.planner}" + (f", predictor {self.predictor}" if self.by_predictor else "")

    def keys(self) -> list[tuple]:
        if self.by_predictor:
            return [(self.planner, self.predictor, self.scene, s) for s in self.seeds]
        return [(self.planner, self.scene, s) for s in self.seeds]


def run_chunk(chunk: Chunk) -> list[dict]:
    """Run a chunk's episodes as one batch and return their ``to_dict()`` rows
    (in seed order), after importing the chunk's plug-in modules. Uses torch's
    current thread count: workers set it to 1."""
    if chunk.imports:
        from ..registry import import_plugins

        import_plugins(chunk.imports)
    from ..runner import run_episodes  # heavy imports only where episodes run

    results = run_episodes(chunk.scene, chunk.planner_cfg, seeds=list(chunk.seeds), max_steps=chunk.max_steps,
                           record=False, batch_size=None, loop=chunk.loop)
    return [r.to_dict() for r in results]


def init_worker() -> None:
    """Initializer of every worker process: one torch thread, and no SIGINT.

    One thread: the workers already use every core, and extra threads per process
    only oversubscribe them. SIGINT ignored: Ctrl-C reaches the whole process
    group, and the main process alone decides what to do with it (a worker dying
    of it would break the pool and print a traceback per worker).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import torch

    torch.set_num_threads(1)
    with contextlib.suppress(RuntimeError):  # only settable before the first parallel work
        torch.set_num_interop_threads(1)


def worker_imports(cfg: EvalConfig) -> tuple[str, ...]:
    """The modules a worker imports before it runs ``cfg``'s episodes: every
    ``--import`` of this process (:func:`torchprobe.registry.imported_plugins`),
    and the modules that define the predictors run (``cfg.predictors``, else
    ``cfg.loop.predictor``) where they are plug-ins imported another way (not for
    a class defined in ``__main__``)."""
    from ..registry import imported_plugins, plugin_spec_of

    specs = list(imported_plugins())
    predictors = sys.modules.get("torchprobe.predictors")
    for name in cfg.predictor_names:
        cls = predictors.PREDICTORS.get(name) if predictors is not None else None
        spec = plugin_spec_of(cls) if cls is not None else None
        if spec is not None and spec not in specs:
            specs.append(spec)
    return tuple(specs)


def make_chunks(cfg: EvalConfig, done: set) -> list[Chunk]:
    """The episodes not in ``done`` (keys as :meth:`EvalConfig.episode_key`) as chunks
    of at most ``cfg.batch_size`` seeds of one arm; seed block by seed block, arms
    in ``cfg.arms`` order; each carries :func:`worker_imports`."""
    imports = worker_imports(cfg)
    arms = cfg.arms
    pending = [[s for s in cfg.seeds if cfg.episode_key(a.planner, a.predictor, cfg.scene, s) not in done]
               for a in arms]
    per_arm = [[tuple(seeds[i:i + cfg.batch_size]) for i in range(0, len(seeds), cfg.batch_size)]
               for seeds in pending]
    out = []
    for k in range(max((len(v) for v in per_arm), default=0)):
        for a, blocks in zip(arms, per_arm):
            if k < len(blocks):
                out.append(Chunk(cfg.scene, cfg.planner_config(a.planner), cfg.loop_config(a.predictor), blocks[k],
                                 cfg.max_steps, imports, by_predictor=bool(cfg.predictors)))
    return out


# --------------------------------------------------------------------------- backends


class ChunkFailed(RuntimeError):
    """A chunk raised in its worker (or the worker died)."""

    def __init__(self, chunk: Chunk, error: BaseException):
        super().__init__(f"{chunk.what}, seeds {chunk.seeds[0]}-{chunk.seeds[-1]}: "
                         f"{type(error).__name__}: {error}")
        self.chunk, self.error = chunk, error


class InProcessBackend:
    """``workers=1``: chunks run one after another in this process (no pool), so a
    debugger or profiler sees them. One torch thread while a chunk runs, as in a
    worker, so the results equal the pool's."""

    limit = 1

    def __init__(self):
        self._queue: deque[Chunk] = deque()

    def submit(self, chunk: Chunk) -> None:
        self._queue.append(chunk)

    def poll(self, timeout: float) -> list[tuple[Chunk, list[dict]]]:
        if not self._queue or timeout == 0:
            return []
        import torch

        chunk = self._queue.popleft()
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return [(chunk, run_chunk(chunk))]
        except Exception as e:
            raise ChunkFailed(chunk, e) from e
        finally:
            torch.set_num_threads(threads)

    @property
    def in_flight(self) -> int:
        return len(self._queue)

    def abort(self) -> None:
        self._queue.clear()

    def close(self) -> None:
        pass


class PoolBackend:
    """``workers`` spawned processes (``concurrent.futures.ProcessPoolExecutor``).

    Spawn, not fork: a forked child would inherit torch's thread pool and any
    locks held by this process's threads (tqdm's, the executor's) mid-state.
    """

    def __init__(self, workers: int):
        ctx = multiprocessing.get_context("spawn")
        self._pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=init_worker)
        # one spare chunk queued per pool, so a worker never waits on this process
        self.limit = workers + 1
        self._futures: dict[cf.Future, Chunk] = {}

    def submit(self, chunk: Chunk) -> None:
        self._futures[self._pool.submit(run_chunk, chunk)] = chunk

    def poll(self, timeout: float) -> list[tuple[Chunk, list[dict]]]:
        if not self._futures:
            return []
        done, _ = cf.wait(list(self._futures), timeout=timeout, return_when=cf.FIRST_COMPLETED)
        out = []
        for fut in done:
            chunk = self._futures.pop(fut)
            try:
                out.append((chunk, fut.result()))
            except Exception as e:  # includes BrokenProcessPool (a worker was killed)
                raise ChunkFailed(chunk, e) from e
        return out

    @property
    def in_flight(self) -> int:
        return len(self._futures)

    def abort(self) -> None:
        """Drop queued chunks and stop the workers now (their chunks are lost)."""
        for fut in self._futures:
            fut.cancel()
        self._futures.clear()
        # the executor has no public "terminate": its workers would finish their
        # (possibly minutes-long) chunk first
        procs = list((getattr(self._pool, "_processes", None) or {}).values())
        for p in procs:
            with contextlib.suppress(Exception):
                p.terminate()
        self._pool.shutdown(wait=False, cancel_futures=True)
        # a worker the pool started after the first look (it starts them as chunks
        # are queued) would otherwise linger until it has imported torch and seen
        # the shutdown (found: the SIGINT test saw one still alive, now and then)
        for _ in range(3):  # until no new worker turns up
            late = [p for p in (getattr(self._pool, "_processes", None) or {}).values() if p not in procs]
            if not late:
                break
            for p in late:
                with contextlib.suppress(Exception):
                    p.terminate()
            procs += late
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(timeout=5)

    def close(self) -> None:
        # every future is done here; the idle workers exit on their own (taking a
        # second or two to tear torch down) while this process builds the tables,
        # and the interpreter joins them at exit
        self._pool.shutdown(wait=False, cancel_futures=True)


def resolve_workers(workers: int) -> int:
    """``workers`` or, for 0, the number of cores this process may use."""
    if workers > 0:
        return workers
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def make_backend(cfg: EvalConfig):
    """The backend object of ``cfg.backend`` (see :class:`PoolBackend` for the interface)."""
    if cfg.backend == "ray":
        from .ray_backend import RayBackend

        return RayBackend(cfg)
    workers = resolve_workers(cfg.workers)
    return InProcessBackend() if workers == 1 else PoolBackend(workers)


# --------------------------------------------------------------------------- SIGINT


class EvalInterrupted(KeyboardInterrupt):
    """The evaluation stopped on Ctrl-C; ``folder`` holds what finished."""

    def __init__(self, folder: Path, done: int, total: int):
        super().__init__(f"interrupted: {done} of {total} episodes are saved in {folder}; "
                         f"run the same evaluation on that folder to resume")
        self.folder, self.done, self.total = folder, done, total


class _SigintGuard:
    """Turns SIGINT into a flag, raising KeyboardInterrupt only inside
    :meth:`interruptible` sections (waiting on workers, running a chunk here), so a
    Ctrl-C can never land in the middle of a store append or a submit."""

    def __init__(self):
        self.requested = False
        self._armed = False
        self._old: Any = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)

    def _handler(self, signum, frame):
        self.requested = True
        if self._armed:
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        if self.requested:
            raise KeyboardInterrupt
        self._armed = True
        try:
            yield
        finally:
            self._armed = False


# --------------------------------------------------------------------------- the run folder


def default_folder(cfg: EvalConfig, runs_root: str | Path = "runs") -> Path:
    """A fresh ``runs_root/<scene>__<planners>__<first_seed>__<YYYYmmdd-HHMMSS>``
    (``<scene>__<planners>__<predictors>__...`` with ``predictors``;
    ``<name>__<time>`` when ``cfg.name`` is set; ``-2``, ``-3``... if taken)."""
    planners = "+".join(cfg.planners)
    if cfg.predictors:
        planners += "__" + "+".join(re.sub(r"[^A-Za-z0-9_+-]", "", p) for p in cfg.predictors)
    if len(planners) > 40:
        planners = "multi"
    scene = re.sub(r"[^A-Za-z0-9_+-]", "", cfg.scene)  # "A.1" -> "A1", as `torchprobe run` names it
    tag = cfg.name or f"{scene}__{planners}__{cfg.first_seed}"
    base = Path(runs_root) / f"{tag}__{time.strftime('%Y%m%d-%H%M%S')}"
    folder, k = base, 1
    while folder.exists():
        k += 1
        folder = base.with_name(f"{base.name}-{k}")
    return folder


def _write_atomic(path: Path, text: str) -> None:
    """``path`` holds ``text`` or, on any error (``OSError`` naming the file), what it
    held before; the temporary file is removed."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if e.filename is None:  # a failed write or fsync names no file
            e.filename = str(tmp)
        raise
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _config_yaml(cfg: EvalConfig) -> str:
    return ("# torchprobe eval: the fully resolved config of this run folder. Fields other than\n"
            f"# {', '.join(EXECUTION_FIELDS)} must stay the same to resume it.\n"
            + yaml.safe_dump(to_dict(cfg), sort_keys=False))


def prepare_folder(cfg: EvalConfig, folder: Path, resume: bool = True) -> None:
    """Create ``folder`` with its config.yaml, or check that an existing run folder
    was started with the same config (else :class:`ConfigError` listing the fields
    that differ). Execution fields may differ; config.yaml then records the new ones."""
    saved_path = folder / "config.yaml"
    if saved_path.exists():
        if not resume:
            raise ConfigError(f"run folder {folder} exists; resume it, or choose another folder")
        # read once: loaded, and checked for absent fields; a malformed file is a ConfigError naming it
        raw = read_yaml_file(saved_path) or {}
        try:
            if not isinstance(raw, dict):
                raise ConfigError(f"expected a mapping at the top level, got {type(raw).__name__}")
            saved = load_eval_config(raw)
        except ConfigError as e:
            raise ConfigError(f"{saved_path} cannot be loaded with this version of torchprobe ({e}); "
                              f"start a new run folder") from None
        diff = config_differences(saved, cfg)
        absent = [(k, "absent (written by an older torchprobe)", v) for k, v in fields_absent(raw, cfg)]
        diff = [d for d in diff if d[0] not in {k for k, _, _ in absent}] + absent  # each field once
        if diff:
            lines = "\n".join(f"  {k}: saved {a!r}, now {b!r}" for k, a, b in diff)
            raise ConfigError(f"run folder {folder} was started with a different config, so its results "
                              f"cannot be extended with this one. Differing fields:\n{lines}\n"
                              f"Run with the saved settings (see {saved_path}) to resume it, or pass "
                              f"another --run-dir.")
        if saved != cfg:
            _write_atomic(saved_path, _config_yaml(cfg))
        return
    if folder.exists() and any(p.name != ".lock" for p in folder.iterdir()):
        raise ConfigError(f"{folder} is not a run folder (no config.yaml) and is not empty; "
                          f"pass a new or empty folder")
    folder.mkdir(parents=True, exist_ok=True)
    _write_atomic(saved_path, _config_yaml(cfg))


@contextlib.contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``folder/.lock`` (POSIX ``flock``): two evaluations
    appending to one results.jsonl would interleave their episodes. The OS
    releases the lock when the process dies, however it dies."""
    try:
        import fcntl
    except ImportError:  # Windows: no lock
        yield
        return
    fh = open(folder / ".lock", "a+")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"another evaluation is running in {folder} (it holds {folder / '.lock'}); "
                              f"wait for it or stop it first") from None
        yield
    finally:
        fh.close()


def check_runnable(cfg: EvalConfig) -> None:
    """Fail early, in this process, on a scene or predictor that does not exist
    (the config loader accepts any name: scenes may be registered later). A
    predictor not registered is looked up among the entry points of
    ``torchprobe.predictors`` (:func:`~torchprobe.predictors.find_predictor`).
    With ``predictors`` those are checked (``loop.predictor`` does not run)."""
    from ..run_command import check_predictor

    if cfg.predictors:
        for i, name in enumerate(cfg.predictors):
            check_predictor(name, f"config.predictors[{i}]")
    else:
        check_predictor(cfg.loop.predictor)
    from ..envs.registration import LANE_CHANGE_SCENE_IDS

    if cfg.scene in LANE_CHANGE_SCENE_IDS:  # a built-in preset: no need to build one (highway-env import)
        return
    from ..envs import make_env

    try:
        env = make_env(cfg.scene)
    except Exception as e:
        raise ConfigError(f"config.scene: cannot make scene {cfg.scene!r}: {e}") from None
    env.close()


# --------------------------------------------------------------------------- summaries


def timing_summary(rows: Sequence[dict], wall_s: float) -> dict:
    """Where the workers' time went, each batch counted once (by ``batch_id``).

    Returns seconds and shares: wall_s (the session's wall time, given),
    worker_s (sum of the batches' wall times), stage_s / stage_share (the
    :data:`STAGE_GROUPS` split of the staged time; shares of worker_s), other_s
    (env resets, result building), batches, episodes, worker_s_per_episode.
    """
    batches: dict[str, tuple[dict, float]] = {}
    for r in rows:
        bid = r.get("batch_id")
        if bid and bid not in batches:
            batches[bid] = (r.get("timing") or {}, float(r.get("wall_s") or 0.0))
    stage = {g: sum(float(t.get(k) or 0.0) for t, _ in batches.values() for k in keys)
             for g, keys in STAGE_GROUPS.items()}
    worker = sum(w for _, w in batches.values())
    staged = sum(stage.values())
    worker = max(worker, staged)
    share = {g: (v / worker if worker > 0 else math.nan) for g, v in stage.items()}
    return dict(wall_s=round(wall_s, 3), worker_s=round(worker, 3), stage_s={g: round(v, 3) for g, v in stage.items()},
                stage_share={g: (round(v, 4) if math.isfinite(v) else None) for g, v in share.items()},
                other_s=round(worker - staged, 3), batches=len(batches), episodes=len(rows),
                worker_s_per_episode=round(worker / len(rows), 3) if rows else None)


def format_timing(t: dict, episodes_run: int, episodes_skipped: int) -> str:
    """The timing summary as two lines of text."""
    parts = ", ".join(f"{g} {t['stage_s'][g]:.1f} s ({100 * (t['stage_share'][g] or 0):.0f} %)" for g in STAGE_GROUPS)
    return (f"wall time {t['wall_s']:.1f} s this session ({episodes_run} episodes run, {episodes_skipped} "
            f"already done)\nworker time {t['worker_s']:.1f} s over {t['batches']} batches "
            f"({t['worker_s_per_episode'] or 0:.2f} s/episode): {parts}, other {t['other_s']:.1f} s")


def reference_arm(cfg: EvalConfig, present: Sequence[str]) -> str:
    """The arm every other is tested against: probing's (with the first listed
    predictor among ``present``), else the first present arm."""
    probing = [a.label for a in cfg.arms if a.planner == "probing" and a.label in present]
    return probing[0] if probing else present[0]


def build_table(cfg: EvalConfig, rows: list[dict]):
    """``evaluation.table.summarize`` of the rows with the config's metric set, one
    column per arm (rows relabelled :meth:`EvalConfig.row_label`; the planner
    itself unless predictors are compared), tests against :func:`reference_arm`."""
    from .table import INTERSECTION_METRICS, LANE_CHANGE_METRICS, summarize

    metrics = LANE_CHANGE_METRICS if cfg.metrics == "lane_change" else INTERSECTION_METRICS
    if cfg.compares_predictors:
        rows = [dict(r, planner=cfg.row_label(r)) for r in rows]
    labels = {str(r["planner"]) for r in rows}
    present = [a.label for a in cfg.arms if a.label in labels]
    if not present:
        return None
    return summarize(rows, metrics, planners=present, reference=reference_arm(cfg, present))


@dataclass
class EvalOutcome:
    """What :func:`run_evaluation` did.

    folder: the run folder. rows: every stored episode of the work list
    (``to_dict()`` dicts), ordered by arm (config order) then seed.
    table: the ``EvalTable`` (None when there are no rows). timing:
    :func:`timing_summary`. episodes_run: episodes computed in this call;
    episodes_skipped: found in the store.
    """

    folder: Path
    rows: list[dict]
    table: Any
    timing: dict
    episodes_run: int
    episodes_skipped: int


def _write_outputs(cfg: EvalConfig, folder: Path, rows: list[dict], timing: dict, run: int, skipped: int,
                   total: int, progress: bool = False):
    try:
        return _write_tables(cfg, folder, rows, timing, run, skipped, total, progress)
    except OSError as e:  # the episodes are stored already: say so
        from ..cli import add_note

        add_note(e, f"writing the tables and dashboard of {folder}; its results.jsonl holds all {len(rows)} "
                    f"episodes: run the same command again to rebuild them")
        raise


def _write_tables(cfg: EvalConfig, folder: Path, rows: list[dict], timing: dict, run: int, skipped: int,
                  total: int, progress: bool = False):
    from ..run_command import Phases

    phases = Phases("torchprobe eval", enabled=progress)
    with phases("tables"):
        table = build_table(cfg, rows)
        summary = dict(name=cfg.name, folder=str(folder), scene=cfg.scene, planners=list(cfg.planners),
                       predictors=list(cfg.predictor_names), arms=[a.label for a in cfg.arms],
                       seeds=[cfg.first_seed, cfg.first_seed + cfg.episodes - 1],
                       episodes=dict(total=total, stored=len(rows), run_this_session=run, skipped=skipped),
                       timing=timing, table=table.to_dict() if table is not None else None)
        if table is not None:
            _write_atomic(folder / "table.md", table.to_markdown())
            _write_atomic(folder / "table.csv", table.to_csv())
    if cfg.dashboard and rows:
        from .report import write_eval_report

        summary["files"] = [str(f) for f in write_eval_report(cfg, folder, rows, table, phases=phases)]
        summary["tensorboard"] = f"tensorboard --logdir {folder / 'tensorboard'} --host 127.0.0.1"
    _write_atomic(folder / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    return table


# --------------------------------------------------------------------------- the engine


def run_evaluation(cfg: EvalConfig, out_dir: str | Path | None = None, resume: bool = True,
                   progress: bool = True, runs_root: str | Path = "runs") -> EvalOutcome:
    """Run (or resume) an evaluation and write its tables; see the module docstring.

    Args:
        cfg: what to run.
        out_dir: the run folder. An existing one (with config.yaml) is resumed:
            its config must equal ``cfg`` up to the execution fields. None: a new
            :func:`default_folder` under ``runs_root``.
        resume: False refuses an existing run folder instead of resuming it.
        progress: a tqdm bar (stderr) over the episodes, with ETA, then one
            line per report phase (tables, sample episodes, dashboard, figures)
            with its time.

    Raises:
        ConfigError: unknown scene or predictor, a folder with another config.
        EvalInterrupted: on Ctrl-C (the finished episodes are saved).
        RuntimeError: a chunk failed in its worker (the finished ones are saved).
        OSError: a file could not be read or written (disk full...), naming it;
            every episode stored before stays in results.jsonl, and running again resumes.
    """
    t0 = time.perf_counter()
    folder = Path(out_dir) if out_dir is not None else default_folder(cfg, runs_root)
    fresh = not (folder / "config.yaml").exists()
    if fresh:  # before creating anything: a typo in the scene should leave no folder behind
        check_runnable(cfg)
    prepare_folder(cfg, folder, resume)
    with folder_lock(folder):
        store = open_store(cfg, folder / "results.jsonl")
        wanted = {cfg.episode_key(a.planner, a.predictor, cfg.scene, s) for a in cfg.arms for s in cfg.seeds}
        done = store.done_keys() & wanted
        chunks = make_chunks(cfg, done)
        if chunks and not fresh:
            check_runnable(cfg)  # a finished run only rebuilds its tables: no env needed
        total, skipped = len(wanted), len(done)
        if progress:
            print(f"torchprobe eval: run folder {folder} ({skipped} of {total} episodes already done)",
                  file=sys.stderr, flush=True)
        run = _run_chunks(cfg, chunks, store, folder, skipped, total, progress)
        order = {p: i for i, p in enumerate(cfg.planners)}
        pred_order = {p: i for i, p in enumerate(cfg.predictors)}  # (): one predictor, by planner alone
        rows = sorted((r for r in store.load() if cfg.row_key(r) in wanted),
                      key=lambda r: (order[r["planner"]], pred_order.get(r.get("predictor"), 0), r["seed"]))
        timing = timing_summary(rows, time.perf_counter() - t0)
        table = _write_outputs(cfg, folder, rows, timing, run, skipped, total, progress)
    return EvalOutcome(folder=folder, rows=rows, table=table, timing=timing, episodes_run=run,
                       episodes_skipped=skipped)


def _run_chunks(cfg: EvalConfig, chunks: list[Chunk], store: ResultStore, folder: Path, skipped: int,
                total: int, progress: bool) -> int:
    """Run the chunks on the configured backend, storing each as it finishes;
    returns the number of episodes run."""
    if not chunks:
        return 0
    from tqdm.auto import tqdm

    queue = deque(chunks)
    ran = 0
    bar = tqdm(total=total, initial=skipped, unit="ep", desc=f"eval {cfg.scene}", disable=not progress,
               file=sys.stderr, dynamic_ncols=True, smoothing=0.1)
    backend = None
    guard = _SigintGuard()

    def store_chunk(chunk: Chunk, rows: list[dict]) -> None:
        nonlocal ran
        got = sorted(row_key(r, chunk.by_predictor) for r in rows)
        if got != sorted(chunk.keys()):  # a worker bug must not corrupt the store silently
            raise RuntimeError(f"worker returned episodes {got}, expected {sorted(chunk.keys())}")
        try:
            store.append(rows)
        except OSError as e:  # disk full, file size limit...: the store kept every earlier episode intact
            from ..cli import add_note

            add_note(e, f"evaluation stopped: {skipped + ran} of {total} episodes are saved in {folder}; "
                        f"run the same command again to resume")
            raise
        ran += len(rows)
        bar.update(len(rows))

    with guard:
        try:
            with guard.interruptible():  # starting workers can take seconds
                backend = make_backend(cfg)
            while queue or backend.in_flight:
                while queue and backend.in_flight < backend.limit:
                    backend.submit(queue.popleft())
                with guard.interruptible():
                    finished = backend.poll(timeout=0.5)
                for chunk, rows in finished:
                    store_chunk(chunk, rows)
                bar.set_postfix_str(f"{backend.in_flight} chunks running", refresh=False)
                if guard.requested:
                    raise KeyboardInterrupt
            backend.close()
            backend = None
        except KeyboardInterrupt:
            if backend is not None:
                with contextlib.suppress(Exception):  # keep what already finished
                    for chunk, rows in backend.poll(timeout=0):
                        store_chunk(chunk, rows)
            raise EvalInterrupted(folder, skipped + ran, total) from None
        except ChunkFailed as e:
            from ..cli import add_note, user_error_message

            if user_error_message(e.error) is not None:  # e.g. a damaged checkpoint: the worker's error as is
                add_note(e.error, f"evaluation stopped ({e.chunk.what}, seeds {e.chunk.seeds[0]}-"
                                  f"{e.chunk.seeds[-1]}): {skipped + ran} of {total} episodes are saved in "
                                  f"{folder}; run the same command again to resume")
                raise e.error from e.error.__cause__  # (in a pool: the worker's traceback)
            raise RuntimeError(f"evaluation stopped: a chunk failed ({e}). {skipped + ran} of {total} episodes "
                               f"are saved in {folder}; run the same evaluation again to resume.") from e.error
        finally:
            if backend is not None:  # not finished normally: stop the workers now
                backend.abort()
            bar.close()
    return ran
