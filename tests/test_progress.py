"""Progress on stderr: `torchprobe run`'s bar over the episodes' steps (ETA, episodes
done) and its report phases, `torchprobe eval`'s report phases after its bar; and
rendering without SDL's XDG_RUNTIME_DIR warning (frames still drawn, not black)."""
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from torchprobe.run_command import Phases, StepProgress

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _loop(steps, done, limit=10, max_steps=None):
    scene = SimpleNamespace(duration_steps=limit)
    eps = [SimpleNamespace(steps=s, done=d, env=SimpleNamespace(unwrapped=SimpleNamespace(scene=scene)))
           for s, d in zip(steps, done)]
    return SimpleNamespace(episodes=eps, max_steps=max_steps)


def test_step_progress_counts_steps_and_finished_episodes():
    with StepProgress(5, "test", enabled=False) as p:
        loop = _loop([0, 0], [False, False], limit=10, max_steps=4)
        p.start_batch(loop)
        assert p.total == 5 * 4 and p.n == 0  # max_steps < the scene's 10 steps
        loop.episodes[0].steps, loop.episodes[1].steps = 2, 2
        loop.episodes[1].done = True  # ended early (a crash): all of its steps count now
        p.update()
        assert p.n == 2 + 4 and p.finished == 1 and p.bar.postfix == "1/5 episodes done"
        p.end_batch()
        assert p.n == 8 and p.finished == 2
        p.start_batch(_loop([0, 0, 0], [False] * 3, limit=3))  # the total follows the limits seen
        assert p.total == 8 + 9


def test_phases_print_one_line_each_with_its_time(capsys):
    phases = Phases("torchprobe x")
    with phases("tables"):
        pass
    with phases("sample episodes", own_output=True):
        print("a bar of its own", file=sys.stderr)
    with pytest.raises(KeyError), phases("figures"):
        raise KeyError("x")
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("torchprobe x: tables ... ") and err[0].endswith(" s")
    assert err[1] == "a bar of its own" and err[2].startswith("torchprobe x: sample episodes: ")
    assert err[3].startswith("torchprobe x: figures ... failed after ")
    assert set(phases.times) == {"tables", "sample episodes", "figures"}
    Phases("quiet", enabled=False)("x").__enter__()
    assert capsys.readouterr().err == ""


@pytest.mark.slow
def test_run_shows_progress_and_renders_without_the_xdg_warning(tmp_path):
    """A real `torchprobe run` (2 episodes, 3 steps, dashboard with one GIF) in a fresh
    process without XDG_RUNTIME_DIR (SDL initialises there, at the first frame)."""
    env = {k: v for k, v in os.environ.items() if k not in ("XDG_RUNTIME_DIR", "SDL_VIDEODRIVER")}
    env["OMP_NUM_THREADS"] = "1"
    r = subprocess.run([sys.executable, "-m", "torchprobe.cli", "run", "--scene", "A.1", "--set", "planner.iterations=2",
                        "--set", "planner.name=no_probing", "--set", "planner.guesses=[warm]", "--max-steps", "3",
                        "--seeds", "0-1", "--out-dir", str(tmp_path)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    err = r.stderr
    assert "XDG_RUNTIME_DIR" not in err
    assert "run A.1 no_probing" in err and "6/6" in err and "2/2 episodes done" in err
    lines = err.replace("\r", "\n").splitlines()
    for phase in ("summary", "dashboard (1 video)", "figures"):
        assert any(line.startswith(f"torchprobe run: {phase} ... ") and line.endswith(" s") for line in lines), err
    from PIL import Image, ImageSequence

    (gif,) = list(tmp_path.rglob("A.1_seed0.gif"))
    frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(gif))]
    for f in frames:  # the road, the lanes and the cars: not a black (dummy-driver) frame
        assert f.mean() > 50 and len(np.unique(f.reshape(-1, 3), axis=0)) >= 4
    assert "torchprobe run" not in r.stdout and "run folder:" in r.stdout  # progress stays off stdout


def test_run_no_progress_is_silent(tmp_path, capsys):
    from torchprobe.cli import main

    assert main(["run", "--scene", "A.1", "--set", "planner.iterations=2", "--set", "planner.name=no_probing",
                 "--set", "planner.guesses=[warm]", "--max-steps", "2", "--set", "dashboard=false",
                 "--no-progress", "--out-dir", str(tmp_path)]) == 0
    assert capsys.readouterr().err == ""


def test_eval_reports_its_phases(tmp_path, capsys):
    from torchprobe.evaluation.config import load_eval_config
    from torchprobe.evaluation.evaluate import run_evaluation

    cfg = load_eval_config(None, ["episodes=1", "planners=[no_probing]", "max_steps=3", "planner.iterations=2",
                                  "workers=1", "video_episodes=1"])
    run_evaluation(cfg, tmp_path / "run", progress=True)
    lines = capsys.readouterr().err.replace("\r", "\n").splitlines()
    assert any("eval MC sample episodes" in line and "1/1 episodes done" in line for line in lines)
    for start in ("torchprobe eval: tables ... ", "torchprobe eval: sample episodes (1 re-run recorded and rendered): ",
                  "torchprobe eval: dashboard (1 episode, 1 video) ... ", "torchprobe eval: figures ... "):
        assert any(line.startswith(start) and line.endswith(" s") for line in lines), (start, lines)
