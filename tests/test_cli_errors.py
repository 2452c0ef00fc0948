"""Every user error of the `torchprobe` CLI is one line `torchprobe: ...` on stderr and
exit code 2, naming the file or field; --debug shows the traceback; a bug keeps it.

All in process (``torchprobe.cli.main``) and before any episode runs: fast.
"""
import errno
import os

import pytest

from torchprobe.cli import main
from torchprobe.evaluation.config import load_eval_config
from torchprobe.evaluation.evaluate import prepare_folder

# an evaluation that nothing here gets to run (every error comes first)
EVAL = ["--no-progress", "--workers", "1", "--set", "episodes=2", "--set", "planners=[no_probing]",
        "--set", "max_steps=2", "--set", "planner.iterations=2", "--set", "dashboard=false"]


def one_line_error(capsys, argv, *names):
    """Run ``torchprobe argv``: exit code 2 and one stderr line holding each of ``names``."""
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("torchprobe"), lines[0]
    for name in names:
        assert str(name) in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def files(tmp_path):
    (tmp_path / "bad.yaml").write_text("episodes: 3\nplanners: [probing\n")
    (tmp_path / "tag.yaml").write_text("scene: !!python/object/apply:os.system [echo hi]\n")
    (tmp_path / "binary.yaml").write_bytes(bytes(range(128, 256)) * 4)
    (tmp_path / "folder.yaml").mkdir()
    (tmp_path / "afile").write_text("not a folder\n")
    return tmp_path


# --------------------------------------------------------------------------- presets and --set


def test_malformed_yaml_preset(capsys, files):
    line = one_line_error(capsys, ["demo", "--config", files / "bad.yaml"], f"{files / 'bad.yaml'}:3:1", "invalid YAML")
    assert "config error" in line


def test_malformed_yaml_in_a_set_value(capsys):
    one_line_error(capsys, ["run", "--set", "planner.guesses=[warm"], "planner.guesses=[warm", "invalid YAML")


def test_python_tag_in_a_preset(capsys, files):
    one_line_error(capsys, ["eval", "--preset", files / "tag.yaml"], f"{files / 'tag.yaml'}:1:", "python/object")


def test_binary_preset(capsys, files):
    one_line_error(capsys, ["run", "--config", files / "binary.yaml"], files / "binary.yaml", "not a UTF-8")


@pytest.mark.parametrize("argv", [["demo", "--config"], ["run", "--config"], ["eval", "--preset"]])
def test_missing_preset(capsys, files, argv):
    line = one_line_error(capsys, argv + [files / "missing.yaml"], files / "missing.yaml")
    assert line == f"torchprobe: {os.strerror(errno.ENOENT)}: {files / 'missing.yaml'}"


def test_preset_that_is_a_folder(capsys, files):
    one_line_error(capsys, ["run", "--config", files / "folder.yaml"], os.strerror(errno.EISDIR),
                   files / "folder.yaml")


# --------------------------------------------------------------------------- output paths


@pytest.mark.parametrize("argv", [["eval", "--run-dir", "{f}/run"], ["eval", "--out-root", "{f}/runs/x"],
                                  ["eval", "--run-dir", "{f}"]])
def test_eval_folder_under_a_file(capsys, files, argv):
    argv = [a.format(f=files / "afile") for a in argv]
    one_line_error(capsys, argv + EVAL, os.strerror(errno.ENOTDIR), files / "afile")
    assert (files / "afile").read_text() == "not a folder\n"


def test_run_out_dir_under_a_file(capsys, files):
    one_line_error(capsys, ["run", "--out-dir", files / "afile" / "runs", "--max-steps", "2"],
                   os.strerror(errno.ENOTDIR), files / "afile")


def test_bench_and_predictor_outputs_under_a_file_fail_before_the_work(capsys, files):
    # each would write its file only at the end of minutes of work
    for argv in (["bench", "--quick", "--out", files / "afile" / "bench.json"],
                 ["predictors", "record", "--episodes", "1", "--out", files / "afile" / "rec.npz"],
                 ["predictors", "train", "--data", files / "missing.npz", "--out", files / "afile" / "m.pt"],
                 ["predictors", "bench", "--data", files / "missing.npz", "--out-dir", files / "afile" / "b"]):
        one_line_error(capsys, argv, os.strerror(errno.ENOTDIR), files / "afile")


def test_predictor_training_never_writes_the_shipped_checkpoint_by_default(capsys, tmp_path, monkeypatch):
    from torchprobe.cli import build_parser
    from torchprobe.predictors.learned import DEFAULT_CHECKPOINT

    args = build_parser().parse_args(["predictors", "train", "--data", "x.npz"])
    assert args.out == "runs/predictors/learned.pt"
    monkeypatch.chdir(tmp_path)
    before = DEFAULT_CHECKPOINT.stat().st_mtime_ns
    one_line_error(capsys, ["predictors", "train", "--data", tmp_path / "missing.npz"], tmp_path / "missing.npz")
    assert DEFAULT_CHECKPOINT.stat().st_mtime_ns == before


def test_unwritable_run_folder(capsys, files, monkeypatch):
    folder = files / "ro"
    folder.mkdir()
    if os.geteuid() != 0:
        folder.chmod(0o500)
    else:  # root writes anywhere: the write fails as it would without the permission
        import torchprobe.evaluation.evaluate as evaluate

        def denied(path, text):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))

        monkeypatch.setattr(evaluate, "_write_atomic", denied)
    try:
        one_line_error(capsys, ["eval", "--run-dir", folder] + EVAL, os.strerror(errno.EACCES), folder)
    finally:
        folder.chmod(0o700)


# --------------------------------------------------------------------------- damaged run folders


def _run_folder(path):
    """A run folder of EVAL's config with no results yet."""
    cfg = load_eval_config(None, [a for a in EVAL if "=" in a])
    prepare_folder(cfg, path)
    return path


def test_corrupt_middle_line_of_results(capsys, tmp_path):
    folder = _run_folder(tmp_path / "run")
    row = '{"planner": "no_probing", "scene": "MC", "seed": %d}\n'
    (folder / "results.jsonl").write_text(row % 0 + '{"planner": "no_pro\n' + row % 1)
    line = one_line_error(capsys, ["eval", "--run-dir", folder] + EVAL, folder / "results.jsonl", "line 2")
    assert "corrupt" in line


def test_malformed_saved_config_of_a_run_folder(capsys, tmp_path):
    folder = _run_folder(tmp_path / "run")
    (folder / "config.yaml").write_text("scene: MC\nplanners: [no_probing\n")
    one_line_error(capsys, ["eval", "--run-dir", folder] + EVAL, f"{folder / 'config.yaml'}:3:1", "invalid YAML")


def test_a_user_error_in_a_worker_is_one_line_too(capsys, tmp_path, monkeypatch):
    import torchprobe.evaluation.evaluate as evaluate
    from torchprobe.predictors.learned_model import CheckpointError

    def broken(chunk):
        raise CheckpointError("checkpoint x.pt: not a torchprobe learned-predictor checkpoint")

    monkeypatch.setattr(evaluate, "run_chunk", broken)
    line = one_line_error(capsys, ["eval", "--run-dir", tmp_path / "run"] + EVAL, "checkpoint x.pt",
                          "0 of 2 episodes are saved")
    assert "resume" in line


# --------------------------------------------------------------------------- plug-ins (--import)


@pytest.mark.parametrize("where", ["before", "after"])
def test_import_of_a_missing_module(capsys, where):
    argv = ["demo", "--print-config"]
    argv = ["--import", "no_such_plugin_xyz"] + argv if where == "before" else argv + ["--import", "no_such_plugin_xyz"]
    line = one_line_error(capsys, argv, "cannot import plug-in 'no_such_plugin_xyz'", "ModuleNotFoundError")
    assert "print-config" not in line


def test_import_of_a_broken_file(capsys, files):
    (files / "broken_plugin.py").write_text("def f(:\n")
    one_line_error(capsys, ["--import", files / "broken_plugin.py", "run", "--print-config"],
                   f"cannot import plug-in '{files / 'broken_plugin.py'}'", "SyntaxError")
    one_line_error(capsys, ["--import", files / "absent.py", "eval", "--print-config"], "no such file",
                   files / "absent.py")


def test_unknown_predictor_fails_before_the_run(capsys, tmp_path):
    one_line_error(capsys, ["run", "--set", "loop.predictor=glk_sped", "--out-dir", tmp_path],
                   "config.loop.predictor: unknown predictor 'glk_sped'", "did you mean 'glk_speed'", "--import")
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------- --debug, and bugs


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_shows_the_traceback(files, where):
    argv = ["demo", "--config", str(files / "missing.yaml")]
    argv = ["--debug"] + argv if where == "before" else argv + ["--debug"]
    with pytest.raises(FileNotFoundError):
        main(argv)


def test_debug_after_a_nested_subcommand(files):
    with pytest.raises(OSError):
        main(["predictors", "record", "--episodes", "1", "--out", str(files / "afile" / "x.npz"), "--debug"])


def test_a_bug_keeps_its_traceback(monkeypatch):
    import torchprobe.demo as demo

    def bug(cfg):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(demo, "run_demo", bug)
    with pytest.raises(ZeroDivisionError):
        main(["demo"])


def test_broken_pipe_is_still_not_an_error(monkeypatch):
    import torchprobe.demo as demo

    def closed(cfg):
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")

    monkeypatch.setattr(demo, "run_demo", closed)
    saved = os.dup(1)
    try:
        assert main(["demo"]) == 0
    finally:
        os.dup2(saved, 1)
        os.close(saved)
