"""The evaluation engine: a tiny real evaluation in process and in a pool, resume,
config checks, and a real `torchprobe eval` killed (SIGKILL / SIGINT) mid-run."""
import argparse
import contextlib
import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings

import pytest
import yaml

from torchprobe.config import ConfigError, to_dict
from torchprobe.evaluation.cli import add_eval_command
from torchprobe.evaluation.cli import main as eval_main
from torchprobe.evaluation.config import load_eval_config
from torchprobe.evaluation.evaluate import (default_folder, make_chunks, open_store, run_evaluation, strip_timing,
                                            timing_summary)
from torchprobe.evaluation.store import ResultStore, StoreWarning, episode_key

# 3 MC scenes x 2 planners, 5 steps each, 3 Adam iterations: a few seconds of work
TINY = ["episodes=3", "planners=[no_probing,probing]", "max_steps=5", "planner.iterations=3", "batch_size=2"]


def tiny(*extra):
    return load_eval_config(None, TINY + list(extra))


def _by_key(rows):
    return {episode_key(r): strip_timing(r) for r in rows}


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    """The tiny evaluation with workers=1 (no pool): (config, folder, outcome)."""
    cfg = tiny("workers=1")
    folder = tmp_path_factory.mktemp("eval") / "run"
    return cfg, folder, run_evaluation(cfg, folder, progress=False)


def test_tiny_evaluation_writes_rows_tables_and_timing(in_process):
    cfg, folder, out = in_process
    assert out.folder == folder and out.episodes_run == 6 and out.episodes_skipped == 0
    assert [(r["planner"], r["seed"]) for r in out.rows] == [(p, s) for p in ("no_probing", "probing")
                                                             for s in (0, 1, 2)]
    assert all(r["scene"] == "MC" and r["steps"] == 5 for r in out.rows)
    # same seeds, hence the same scenes: the agents' φ (drawn from the seed) agree across planners
    for s in (0, 1, 2):
        a, b = (next(r for r in out.rows if r["planner"] == p and r["seed"] == s) for p in ("no_probing", "probing"))
        assert a["agent_phi"] == b["agent_phi"] and a["agent_defensive"] == b["agent_defensive"]
    assert load_eval_config(folder / "config.yaml") == cfg
    assert len((folder / "results.jsonl").read_text().splitlines()) == 6
    md = (folder / "table.md").read_text()
    assert "no_probing" in md and "Success" in md
    assert (folder / "table.csv").read_text().startswith("row,planner")
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["episodes"] == dict(total=6, stored=6, run_this_session=6, skipped=0)
    t = out.timing
    # batch_size 2 -> seeds (0, 1) and (2,) per planner: 4 batches, each counted once
    assert t["batches"] == 4 == summary["timing"]["batches"]
    assert set(t["stage_s"]) == {"simulation", "prediction", "belief", "planning"}
    assert t["worker_s"] >= sum(t["stage_s"].values()) > 0


def test_rerun_runs_nothing_and_rebuilds_the_tables(in_process, tmp_path):
    cfg, folder, out = in_process
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    before = (copy / "results.jsonl").read_bytes()
    (copy / "table.md").unlink()
    again = run_evaluation(cfg, copy, progress=False)
    assert again.episodes_run == 0 and again.episodes_skipped == 6
    assert (copy / "results.jsonl").read_bytes() == before
    assert (copy / "table.md").exists()
    assert again.rows == out.rows
    # execution fields may change between sessions; config.yaml records the new ones
    third = run_evaluation(tiny("workers=2", "batch_size=3", "name=renamed"), copy, progress=False)
    assert third.episodes_run == 0
    assert load_eval_config(copy / "config.yaml").workers == 2


def test_two_workers_give_the_same_results(in_process, tmp_path):
    _, _, out = in_process
    pooled = run_evaluation(tiny("workers=2"), tmp_path / "run", progress=False)
    assert pooled.episodes_run == 6
    assert _by_key(pooled.rows) == _by_key(out.rows)
    assert len({r["batch_id"] for r in pooled.rows}) == 4


def test_resume_with_another_config_names_the_fields(in_process, tmp_path):
    _, folder, _ = in_process
    with pytest.raises(ConfigError, match=r"episodes: saved 3, now 4(.|\n)*planner\.iterations: saved 3, now 5"):
        run_evaluation(tiny("episodes=4", "planner.iterations=5"), folder, progress=False)
    with pytest.raises(ConfigError, match="exists"):
        run_evaluation(tiny("workers=1"), folder, resume=False, progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(ConfigError, match="not a run folder"):
        run_evaluation(tiny(), tmp_path / "other", progress=False)


def test_resume_refuses_a_config_written_before_a_field_existed(in_process):
    # a run folder from an older torchprobe: its config.yaml lacks a field added since,
    # whose default may differ from what that run used; resuming would mix the two
    _, folder, _ = in_process
    path = folder / "config.yaml"
    saved = yaml.safe_load(path.read_text())
    del saved["planner"]["chance"]["circles"]
    path.write_text(yaml.safe_dump(saved, sort_keys=False))
    with pytest.raises(ConfigError, match=r"planner\.chance\.circles: saved 'absent \(written by an older"):
        run_evaluation(tiny(), folder, progress=False)


def test_a_folder_written_before_predictors_existed_resumes(in_process, tmp_path):
    # config.yaml of an older torchprobe has no `predictors`: () does what that run did
    cfg, folder, out = in_process
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    saved = to_dict(cfg)  # (an earlier test edits the fixture's config.yaml)
    assert saved.pop("predictors") == []
    (copy / "config.yaml").write_text(yaml.safe_dump(saved, sort_keys=False))
    again = run_evaluation(tiny("workers=1", "dashboard=false"), copy, progress=False)
    assert again.episodes_run == 0 and again.rows == out.rows
    assert again.table.planners == ("no_probing", "probing")  # columns keyed as before
    assert yaml.safe_load((copy / "config.yaml").read_text())["predictors"] == []  # rewritten: dashboard changed
    # ... but not with predictors now listed (said once)
    with pytest.raises(ConfigError, match=r"predictors: saved \[\], now \['glk_speed', 'constant_velocity'\]") as e:
        run_evaluation(tiny("predictors=[glk_speed, constant_velocity]"), copy, progress=False)
    assert str(e.value).count("predictors:") == 1


def test_the_kernel_backend_is_an_execution_detail(in_process, tmp_path):
    # planner.backend (native / torch kernels, equal to rounding) may change between
    # sessions, and a folder written before the field existed resumes
    cfg, folder, out = in_process
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    saved = to_dict(cfg)
    del saved["planner"]["backend"]
    (copy / "config.yaml").write_text(yaml.safe_dump(saved, sort_keys=False))
    again = run_evaluation(tiny("planner.backend=torch"), copy, progress=False)
    assert again.episodes_run == 0 and again.rows == out.rows
    assert yaml.safe_load((copy / "config.yaml").read_text())["planner"]["backend"] == "torch"


# 2 seeds x 1 planner x 2 predictors; dashboard without videos (the labels, the success curve)
ARMS = ["planners=[probing]", "predictors=[glk_speed, constant_velocity]", "episodes=2", "workers=1",
        "video_episodes=0"]


@pytest.fixture(scope="module")
def arms_run(tmp_path_factory):
    cfg = tiny(*ARMS)
    folder = tmp_path_factory.mktemp("arms") / "run"
    return cfg, folder, run_evaluation(cfg, folder, progress=False)


def test_predictors_are_arms_on_the_same_seeds(arms_run):
    cfg, folder, out = arms_run
    assert [a.label for a in cfg.arms] == ["probing/glk_speed", "probing/constant_velocity"]
    assert out.episodes_run == 4
    assert [(r["planner"], r["predictor"], r["seed"]) for r in out.rows] == [
        ("probing", q, s) for q in ("glk_speed", "constant_velocity") for s in (0, 1)]
    for s in (0, 1):  # same seeds, same scenes
        a, b = (r for r in out.rows if r["seed"] == s)
        assert a["agent_phi"] == b["agent_phi"]
    t = out.table
    assert t.planners == ("probing/glk_speed", "probing/constant_velocity") and t.reference == "probing/glk_speed"
    assert t.baselines == ("probing/constant_velocity",) and t.unmatched == {"probing/constant_velocity": (0, 0)}
    assert t.paired[("probing/constant_velocity", "success")].n_pairs == 2
    assert "success_by_10s" in {m.key for m in t.metrics}
    md = (folder / "table.md").read_text()
    assert "| Metric | probing/glk_speed | probing/constant_velocity |" in md and "vs probing/constant_velocity" in md
    assert "Success by 25 s" in md
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["arms"] == ["probing/glk_speed", "probing/constant_velocity"]
    assert summary["predictors"] == ["glk_speed", "constant_velocity"] and summary["episodes"]["total"] == 4
    assert (folder / "figures" / "success_curve.png").stat().st_size > 1000
    assert {p.name for p in (folder / "tensorboard").iterdir() if p.is_dir()} == {"probing_glk_speed",
                                                                                 "probing_constant_velocity"}
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer

    mux = EventMultiplexer().AddRunsFromDirectory(str(folder / "tensorboard"))
    mux.Reload()
    assert {"eval/success_curve", "eval/metric_bars"} <= set(mux.Runs()["."]["images"])


def test_arms_resume_by_planner_predictor_and_seed(arms_run, tmp_path):
    cfg, folder, out = arms_run
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    lines = (copy / "results.jsonl").read_text().splitlines(keepends=True)
    keep = [ln for ln in lines if not (json.loads(ln)["predictor"] == "constant_velocity"
                                       and json.loads(ln)["seed"] == 1)]
    assert len(keep) == 3
    (copy / "results.jsonl").write_text("".join(keep))
    again = run_evaluation(tiny(*ARMS, "dashboard=false"), copy, progress=False)
    assert (again.episodes_run, again.episodes_skipped) == (1, 3)
    assert _by_key(again.rows) == _by_key(out.rows) and len(again.rows) == 4
    # ResultStore's own key (planner, scene, seed) would see one episode per seed here
    with pytest.warns(StoreWarning, match="duplicate"):
        assert len(ResultStore(copy / "results.jsonl").load()) == 2


def test_arm_store_keeps_predictors_apart_and_drops_true_duplicates(tmp_path):
    def arms(path):  # the store of a run that compares predictors
        return open_store(load_eval_config(None, ["predictors=[a, b]"]), path)

    store = arms(tmp_path / "results.jsonl")
    rows = [dict(planner="probing", predictor=q, scene="MC", seed=0) for q in ("a", "b")]
    store.append(rows + rows[:1])
    with pytest.warns(StoreWarning, match=r"1 duplicate.*'probing', 'a', 'MC', 0"):
        assert store.load() == rows
    with open(store.path, "ab") as fh:  # a torn last line: repaired as ResultStore repairs it
        fh.write(b'{"planner": "probing", "predic')
    with pytest.warns(StoreWarning) as got:
        assert store.load() == rows
    assert any("truncated" in str(w.message) for w in got)
    assert store.path.read_bytes().endswith(b"\n")
    assert arms(tmp_path / "absent.jsonl").load() == []


def test_predictors_config_checks_and_chunks(tmp_path):
    for bad, match in [("predictors=[glk, glk]", "predictors: listed more than once: glk"),
                       ("predictors=['', glk]", r"predictors\[0\]: expected a predictor name")]:
        with pytest.raises(ConfigError, match=match):
            load_eval_config(None, [bad])
    # names are checked when the run starts, before any folder exists, with a did-you-mean
    with pytest.raises(ConfigError, match=r"config\.predictors\[1\]: unknown predictor 'constant_velocty' "
                                          r"\(did you mean 'constant_velocity'\?\)"):
        run_evaluation(tiny("predictors=[glk_speed, constant_velocty]"), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    cfg = load_eval_config(None, ["episodes=3", "batch_size=2", "planners=[cc_mpc,probing]",
                                  "predictors=[glk_speed,learned]", "loop.history_length=8"])
    chunks = make_chunks(cfg, done={("probing", "learned", "MC", 0), ("probing", "MC", 1)})
    assert [(c.planner, c.predictor, c.seeds) for c in chunks] == [
        ("cc_mpc", "glk_speed", (0, 1)), ("cc_mpc", "learned", (0, 1)), ("probing", "glk_speed", (0, 1)),
        ("probing", "learned", (1, 2)), ("cc_mpc", "glk_speed", (2,)), ("cc_mpc", "learned", (2,)),
        ("probing", "glk_speed", (2,))]
    assert all(c.by_predictor and c.loop.history_length == 8 for c in chunks)
    assert chunks[3].keys() == [("probing", "learned", "MC", 1), ("probing", "learned", "MC", 2)]
    assert default_folder(cfg, tmp_path).name.startswith("MC__cc_mpc+probing__glk_speed+learned__0__")
    one = load_eval_config(None, ["predictors=[learned]"])  # one predictor: it replaces loop.predictor
    assert [a.label for a in one.arms] == ["cc_mpc", "no_probing", "probing"]
    assert {c.predictor for c in make_chunks(one, set())} == {"learned"}


def test_unknown_scene_fails_when_the_run_starts_not_when_loading(tmp_path):
    cfg = tiny("scene=intersection_mcc")  # loads: scenes may be registered later
    with pytest.raises(ConfigError, match="scene"):
        run_evaluation(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    with pytest.raises(ConfigError, match="did you mean 'glk'"):
        run_evaluation(tiny("loop.predictor=glkk"), tmp_path / "run", progress=False)


def test_config_validation_and_presets():
    lc = load_eval_config("configs/eval_lane_change.yaml")
    assert (lc.scene, lc.episodes, lc.planners, lc.metrics) == ("MC", 200, ("cc_mpc", "no_probing", "probing"),
                                                                "lane_change")
    inter = load_eval_config("configs/eval_intersection.yaml")
    assert (inter.scene, inter.metrics) == ("intersection_mc", "intersection")
    for bad, field in [("episodes=0", "episodes"), ("batch_size=0", "batch_size"), ("workers=-1", "workers"),
                       ("max_steps=0", "max_steps"), ("first_seed=-1", "first_seed"),
                       ("planners=[probing,probing]", "planners"), ("planners=[probin]", "did you mean 'probing'"),
                       ("backend=rey", "did you mean 'ray'"), ("planner.iteratons=3", "did you mean 'iterations'"),
                       ("episods=3", "did you mean 'episodes'")]:
        with pytest.raises(ConfigError, match=field):
            load_eval_config(None, [bad])


def test_chunks_interleave_planners_by_seed_block():
    cfg = load_eval_config(None, ["episodes=5", "batch_size=2", "first_seed=10", "planners=[cc_mpc,probing]"])
    chunks = make_chunks(cfg, done={("probing", "MC", 10)})
    assert [(c.planner, c.seeds) for c in chunks] == [
        ("cc_mpc", (10, 11)), ("probing", (11, 12)), ("cc_mpc", (12, 13)), ("probing", (13, 14)),
        ("cc_mpc", (14,))]
    assert all(c.planner_cfg.name == c.planner and c.max_steps is None for c in chunks)


def test_default_folder_names(tmp_path):
    cfg = load_eval_config(None, ["scene=A.1", "first_seed=5"])
    folder = default_folder(cfg, tmp_path)
    assert folder.parent == tmp_path and folder.name.startswith("A1__cc_mpc+no_probing+probing__5__")
    folder.mkdir()
    assert default_folder(cfg, tmp_path) != folder or folder.name.endswith("-2")
    assert default_folder(load_eval_config(None, ["name=mc_lc"]), tmp_path).name.startswith("mc_lc__")


def test_timing_summary_counts_each_batch_once():
    t1 = dict(sim_s=1.0, observe_s=1.0, predict_s=2.0, belief_s=1.0, plan_s=4.0)
    t2 = dict(sim_s=0.5, observe_s=0.5, predict_s=0.0, belief_s=0.0, plan_s=1.0)
    rows = [dict(batch_id="a", timing=t1, wall_s=10.0)] * 3 + [dict(batch_id="b", timing=t2, wall_s=2.0)]
    t = timing_summary(rows, wall_s=5.0)
    assert t["stage_s"] == dict(simulation=3.0, prediction=2.0, belief=1.0, planning=5.0)
    assert t["worker_s"] == 12.0 and t["other_s"] == 1.0 and t["batches"] == 2 and t["episodes"] == 4
    assert t["stage_share"]["planning"] == pytest.approx(5 / 12, abs=1e-4)


def test_cli_help_and_print_config(capsys):
    parser = argparse.ArgumentParser(prog="torchprobe")
    add_eval_command(parser.add_subparsers(dest="command"))
    with pytest.raises(SystemExit):
        parser.parse_args(["eval", "--help"])
    text = capsys.readouterr().out
    for needle in ("--run-dir", "--preset", "resum", "results.jsonl", "configs/eval_lane_change.yaml"):
        assert needle in text
    assert eval_main(["eval", "--preset", "configs/eval_lane_change.yaml", "--set", "episodes=20",
                      "--workers", "2", "--print-config"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["episodes"] == 20 and cfg["workers"] == 2 and cfg["planner"]["iterations"] == 30
    assert eval_main(["eval", "--set", "episods=2", "--print-config"]) == 2
    assert "did you mean 'episodes'" in capsys.readouterr().err


# --------------------------------------------------------------------------- killed mid-run

# 4 seeds x 2 planners, one episode per chunk, 2 worker processes: runs for several
# seconds, with results.jsonl growing one line at a time
KILL_ARGS = ["--set", "episodes=4", "--set", "planners=[no_probing,probing]", "--set", "max_steps=5",
             "--set", "planner.iterations=3", "--set", "batch_size=1", "--workers", "2", "--no-progress"]
TOTAL = 8


def _wait_for_lines(path, alive, n=1, timeout=300.0):  # 90 s ran out on a 2-core box under 4x load
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.exists() and path.read_bytes().count(b"\n") >= n:
            return
        if not alive():
            pytest.fail("the evaluation ended before writing a result line")
        time.sleep(0.02)
    pytest.fail("no result line appeared")


def _group_gone(pgid, timeout=10.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


def test_sigkill_then_rerun_resumes_without_recomputing(tmp_path):
    folder = tmp_path / "run"
    results = folder / "results.jsonl"
    cmd = [sys.executable, "-m", "torchprobe.evaluation.cli", "eval", *KILL_ARGS, "--run-dir", str(folder)]
    # own session: the pool's workers share its process group, so killpg reaches them all
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        _wait_for_lines(results, lambda: proc.poll() is None)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=30)
    assert _group_gone(proc.pid), "worker processes survived the kill"
    before = results.read_bytes()
    finished = before.count(b"\n")
    assert 1 <= finished < TOTAL and before.endswith(b"\n")
    with open(results, "ab") as fh:  # a write torn by the kill
        fh.write(b'{"planner": "probing", "scene": "MC", "seed": 3, "succ')

    done = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "dropped a truncated/corrupt last line" in done.stderr
    after = results.read_bytes()
    assert after.startswith(before)  # the finished episodes were kept as they were ...
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["episodes"]["run_this_session"] == TOTAL - finished  # ... and not run again
    keys = [episode_key(json.loads(line)) for line in after.decode().splitlines()]
    assert len(keys) == len(set(keys)) == TOTAL
    assert set(keys) == {(p, "MC", s) for p in ("no_probing", "probing") for s in range(4)}
    assert "Success" in done.stdout and "worker time" in done.stdout


def test_sigint_stops_the_pool_cleanly_with_a_resume_command(tmp_path, capsys):
    """Ctrl-C while the pool runs: exit code 130, the workers stopped, a clean store,
    and the command that resumes. The signal is sent to this process from a thread
    once the first line is stored (the workers ignore SIGINT: they are not sent one)."""
    # workers of earlier tests' pools exit on their own after close() (seconds, more
    # under load): wait for them, so that the check below sees this run's workers only
    # (found: CI's full suite failed on a straggler now and then, never this test alone)
    for p in multiprocessing.active_children():
        p.join(timeout=60)
    folder = tmp_path / "run"
    results = folder / "results.jsonl"
    running = threading.Event()
    running.set()

    def interrupt():
        with contextlib.suppress(BaseException):
            _wait_for_lines(results, running.is_set)
        if running.is_set():
            os.kill(os.getpid(), signal.SIGINT)

    # a SIGINT arriving after the evaluation returned must not stop pytest
    old = signal.signal(signal.SIGINT, lambda *a: None)
    t = threading.Thread(target=interrupt, daemon=True)
    t.start()
    try:
        rc = eval_main(["eval", *KILL_ARGS, "--run-dir", str(folder)])
    finally:
        running.clear()
        t.join(timeout=30)
        signal.signal(signal.SIGINT, old)
    err = capsys.readouterr().err
    assert rc == 130, err[-3000:]
    assert "Resume with:" in err and f"--run-dir {folder}" in err
    # the pool's workers were stopped: a worker the pool was still starting sees the
    # shutdown once its imports finish, so allow it that long to go
    deadline = time.monotonic() + 30
    while multiprocessing.active_children() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert multiprocessing.active_children() == []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean file: no torn line to repair
        rows = ResultStore(results).load()
    assert 1 <= len(rows) < TOTAL
    assert not (folder / "summary.json").exists()
