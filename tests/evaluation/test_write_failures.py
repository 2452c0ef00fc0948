"""A write that fails during an evaluation (disk full, file size limit, a path in the
way) is one clear error, and loses no finished episode: results.jsonl stays
loadable and running again resumes.

The file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored) makes the kernel refuse the
write exactly as a full disk does: a short write, then an error (EFBIG here,
ENOSPC there).
"""
import json
import os
import shutil
import subprocess
import sys
import textwrap
import warnings

import pytest

from torchprobe.cli import main
from torchprobe.evaluation.evaluate import strip_timing
from torchprobe.evaluation.store import ResultStore, episode_key

resource = pytest.importorskip("resource")  # POSIX only

# one planner, 3 seeds of 5 steps, one seed per chunk: three appends of one ~2.4 KB line
EVAL = ["--no-progress", "--workers", "1", "--set", "episodes=3", "--set", "planners=[no_probing]",
        "--set", "max_steps=5", "--set", "planner.iterations=3", "--set", "batch_size=1",
        "--set", "dashboard=false"]


def one_line(err: str) -> str:
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


def load_clean(path):
    """The stored rows; a torn line (a warning) would mean a half-written append was left."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return ResultStore(path).load()


@pytest.mark.slow  # a subprocess (torch import) and 3 episodes: ~15 s on 2 cores
def test_eval_stopped_by_a_full_disk_keeps_its_episodes_and_resumes(tmp_path, capsys):
    folder = tmp_path / "run"
    # config.yaml (~2.5 KB) and the first line fit under 4000 bytes, the second append does not
    script = textwrap.dedent(f"""
        import resource, signal, sys
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # else the kernel kills the process
        resource.setrlimit(resource.RLIMIT_FSIZE, (4000, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
        from torchprobe.cli import main
        sys.exit(main(sys.argv[1:]))
    """)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-c", script, "eval", "--run-dir", str(folder), *EVAL],
                       capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 2, p.stderr
    line = one_line(p.stderr)
    assert line.startswith("torchprobe: File too large: ") and str(folder / "results.jsonl") in line
    assert "1 of 3 episodes are saved" in line and "resume" in line
    data = (folder / "results.jsonl").read_bytes()
    assert data.endswith(b"\n") and data.count(b"\n") == 1  # the failed append left nothing behind
    (saved,) = load_clean(folder / "results.jsonl")
    assert saved["seed"] == 0

    assert main(["eval", "--run-dir", str(folder), *EVAL]) == 0  # no limit now: resumes
    assert "(2 episodes run, 1 already done)" in capsys.readouterr().out
    rows = load_clean(folder / "results.jsonl")
    assert sorted(episode_key(r) for r in rows) == [("no_probing", "MC", s) for s in range(3)]
    assert rows[0] == saved  # the episode of the first session, untouched
    assert (folder / "results.jsonl").read_bytes().startswith(data)
    assert json.loads((folder / "summary.json").read_text())["episodes"]["stored"] == 3


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny evaluation (1 planner x 2 seeds)."""
    folder = tmp_path_factory.mktemp("eval") / "run"
    argv = [a if a != "episodes=3" else "episodes=2" for a in EVAL]
    assert main(["eval", "--run-dir", str(folder), *argv]) == 0
    return folder, argv


@pytest.mark.parametrize("obstacle", ["table.md", "summary.json"])
def test_a_table_that_cannot_be_written_loses_no_episode(finished, tmp_path, capsys, obstacle):
    src, argv = finished
    folder = tmp_path / "run"
    shutil.copytree(src, folder)
    before = (folder / "results.jsonl").read_bytes()
    (folder / obstacle).unlink()
    (folder / obstacle).mkdir()  # os.replace onto a folder fails
    (folder / obstacle / "keep").write_text("x")
    capsys.readouterr()
    assert main(["eval", "--run-dir", str(folder), *argv]) == 2
    line = one_line(capsys.readouterr().err)
    assert str(folder / obstacle) in line and "results.jsonl holds all 2 episodes" in line
    assert (folder / "results.jsonl").read_bytes() == before
    assert not list(folder.glob(".*.tmp"))  # the temporary file is removed
    shutil.rmtree(folder / obstacle)
    assert main(["eval", "--run-dir", str(folder), *argv]) == 0  # rebuilds the tables, runs nothing
    assert (folder / "results.jsonl").read_bytes() == before and (folder / obstacle).is_file()


def test_a_dashboard_that_cannot_be_written_loses_no_episode(finished, tmp_path, capsys):
    src, argv = finished
    folder = tmp_path / "run"
    shutil.copytree(src, folder)
    before = (folder / "results.jsonl").read_bytes()
    (folder / "tensorboard").write_text("a file where the dashboard goes\n")
    argv = argv[:-2] + ["--set", "dashboard=true", "--set", "video_episodes=0"]  # execution fields: may change
    capsys.readouterr()
    assert main(["eval", "--run-dir", str(folder), *argv]) == 2
    line = one_line(capsys.readouterr().err)
    assert str(folder / "tensorboard") in line and "results.jsonl holds all 2 episodes" in line
    assert (folder / "results.jsonl").read_bytes() == before
    assert [strip_timing(r) for r in load_clean(folder / "results.jsonl")] == \
        [strip_timing(r) for r in load_clean(src / "results.jsonl")]
