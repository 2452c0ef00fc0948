"""Plug-ins: `torchprobe --import MODULE` (a module name or a .py file, before or after
the command; also imported in eval's worker processes), the entry-point group
``torchprobe.predictors``, and `--help` without torch."""
import importlib.metadata
import json
import os
import subprocess
import sys
import textwrap

import pytest

from torchprobe import registry
from torchprobe.cli import add_global_flags, build_parser, main, plugin_specs
from torchprobe.predictors import PREDICTORS, find_predictor, make_predictor

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# a predictor that predicts every agent standing still where it is, with a modest covariance
PLUGIN = textwrap.dedent('''
    import torch

    from torchprobe.predictors import Predictor, check_history, register_predictor


    @register_predictor({name!r})
    class StandStill(Predictor):
        """Every agent stays where it is (σ = 1 m), K equally likely copies."""

        def predict(self, obs, state=None):
            chk = check_history(obs, self.config.min_history)
            B, N = obs.agent_mask.shape
            K, T = self.num_modes, self.horizon
            pos = chk.current[..., :2]
            means = pos[:, :, None, None, :].expand(B, N, K, T, 2).contiguous()
            eye = torch.eye(2, dtype=pos.dtype, device=pos.device)
            covs = eye.expand(B, N, K, T, 2, 2).contiguous()
            probs = torch.full((B, N, K), 1.0 / K, dtype=pos.dtype, device=pos.device)
            return self.finish(obs, means, covs, probs, chk.reason)
''')

# the cheapest closed loop that still runs the predictor (as in tests/test_run_command.py)
RUN = ["run", "--scene", "A.1", "--set", "planner.iterations=2", "--set", "planner.name=no_probing",
       "--set", "planner.guesses=[warm]", "--max-steps", "3", "--seeds", "0", "--set", "dashboard=false",
       "--no-progress"]
# a tiny evaluation: 2 episodes of one planner, one per chunk, on 2 worker processes
EVAL = ["eval", "--no-progress", "--workers", "2", "--set", "episodes=2", "--set", "planners=[no_probing]",
        "--set", "max_steps=3", "--set", "planner.iterations=2", "--set", "batch_size=1",
        "--set", "dashboard=false"]


@pytest.fixture
def clean_plugins(tmp_path):
    """Undo what a test's plug-ins (files under tmp_path) registered and imported:
    names, modules, the record of --import, sys.path."""
    predictors, imported, path = dict(PREDICTORS), dict(registry._IMPORTED), list(sys.path)
    yield
    PREDICTORS.clear()
    PREDICTORS.update(predictors)
    for name, module in list(sys.modules.items()):
        if str(getattr(module, "__file__", None) or "").startswith(str(tmp_path)):
            del sys.modules[name]
    registry._IMPORTED.clear()
    registry._IMPORTED.update(imported)
    sys.path[:] = path


def write_plugin(folder, module="stand_still_plugin", name="stand_still"):
    path = folder / f"{module}.py"
    path.write_text(PLUGIN.format(name=name))
    return path


def rows_of(folder):
    return [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()]


# --------------------------------------------------------------------------- --import


def test_import_is_accepted_at_every_level_in_order():
    parser = build_parser()
    add_global_flags(parser)
    args = parser.parse_args(["--import", "a", "predictors", "--import", "b", "train", "--import", "c",
                              "--import", "d.py", "--data", "x.npz"])
    assert plugin_specs(args) == ["a", "b", "c", "d.py"]
    assert plugin_specs(parser.parse_args(["demo"])) == []
    assert plugin_specs(parser.parse_args(["run", "--import", "x"])) == ["x"]


def test_run_with_a_plugin_file(tmp_path, capsys, clean_plugins):
    plugin = write_plugin(tmp_path)
    out = tmp_path / "runs"
    argv = RUN + ["--set", "loop.predictor=stand_still", "--out-dir", str(out)]
    assert main(argv) == 2  # not registered yet: the user's error, before any folder is made
    assert "config.loop.predictor: unknown predictor 'stand_still'" in capsys.readouterr().err
    assert not out.exists()
    assert main(["--import", str(plugin)] + argv) == 0, capsys.readouterr().err
    assert capsys.readouterr().err == ""  # --no-progress: nothing on stderr
    (folder,) = list(out.iterdir())
    (row,) = rows_of(folder)
    assert row["predictor"] == "stand_still" and row["steps"] == 3
    assert registry.imported_plugins() == (str(plugin),)


def test_eval_imports_the_plugin_in_its_workers(tmp_path, capsys, monkeypatch, clean_plugins):
    write_plugin(tmp_path)
    monkeypatch.chdir(tmp_path)  # a module name, found in the current folder
    argv = EVAL + ["--set", "loop.predictor=stand_still"]
    assert main(argv + ["--run-dir", str(tmp_path / "unknown")]) == 2
    assert "unknown predictor 'stand_still'" in capsys.readouterr().err
    run_dir = tmp_path / "eval"
    # after the command, as a subcommand option
    assert main(argv + ["--import", "stand_still_plugin", "--run-dir", str(run_dir)]) == 0, capsys.readouterr().err
    rows = rows_of(run_dir)
    assert sorted(r["seed"] for r in rows) == [0, 1]
    assert {r["predictor"] for r in rows} == {"stand_still"} and all(r["steps"] == 3 for r in rows)
    # workers=2: a process pool, whose workers can build the predictor only by importing the plug-in
    assert len({r["batch_id"] for r in rows}) == 2


def test_worker_imports_name_the_plugin(tmp_path, clean_plugins):
    from torchprobe.evaluation.config import load_eval_config
    from torchprobe.evaluation.evaluate import make_chunks, worker_imports

    plugin = write_plugin(tmp_path, "plugin_by_path", "still_by_path")
    registry.import_plugin(str(plugin))
    cfg = load_eval_config(None, ["episodes=2", "planners=[no_probing]", "loop.predictor=still_by_path"])
    assert worker_imports(cfg) == (str(plugin),)
    assert all(c.imports == (str(plugin),) for c in make_chunks(cfg, set()))
    assert worker_imports(load_eval_config(None, [])) == (str(plugin),)  # every --import, whatever the predictor


def test_import_errors_are_plugin_errors(tmp_path, clean_plugins):
    with pytest.raises(registry.PluginError, match="no_such_plugin_xyz"):
        registry.import_plugin("no_such_plugin_xyz")
    (tmp_path / "broken_plugin.py").write_text("import no_such_dependency_xyz\n")
    with pytest.raises(registry.PluginError, match="broken_plugin.py.*no_such_dependency_xyz"):
        registry.import_plugin(str(tmp_path / "broken_plugin.py"))
    assert "broken_plugin" not in sys.modules
    with pytest.raises(registry.PluginError, match="no such file"):
        registry.import_plugin(str(tmp_path / "absent.py"))
    assert registry.imported_plugins() == ()


# --------------------------------------------------------------------------- entry points


def _entry_points(*eps):
    def fake(**kwargs):
        group = kwargs.get("group")
        return importlib.metadata.EntryPoints(ep for ep in eps if group is None or ep.group == group)
    return fake


def EP(name, value):
    return importlib.metadata.EntryPoint(name=name, value=value, group=registry.PREDICTOR_GROUP)


def test_entry_point_is_loaded_when_the_name_is_missing(tmp_path, monkeypatch, clean_plugins):
    write_plugin(tmp_path, "ep_plugin", "ep_still")
    # a class that does not register itself: registered under the entry point's name
    (tmp_path / "ep_class.py").write_text(PLUGIN.replace("@register_predictor({name!r})\n", ""))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        _entry_points(EP("ep_still", "ep_plugin"), EP("ep_class", "ep_class:StandStill"),
                                      EP("ep_none", "json"), EP("ep_broken", "no_such_module_xyz:X")))
    assert "ep_still" not in PREDICTORS and "ep_plugin" not in sys.modules
    assert registry.entry_point_names(registry.PREDICTOR_GROUP) == ["ep_broken", "ep_class", "ep_none", "ep_still"]
    p = make_predictor("ep_still", horizon=5, num_modes=2)
    assert type(p).__name__ == "StandStill" and p.name == "ep_still" and "ep_plugin" in sys.modules
    assert make_predictor("ep_class").name == "ep_class"
    assert find_predictor("glk") and not find_predictor("no_such_predictor")
    with pytest.raises(registry.PluginError, match="ep_none.*registered no predictor"):
        find_predictor("ep_none")
    with pytest.raises(registry.PluginError, match="ep_broken.*cannot be loaded.*no_such_module_xyz"):
        find_predictor("ep_broken")


def test_run_finds_an_entry_point_predictor(tmp_path, capsys, monkeypatch, clean_plugins):
    write_plugin(tmp_path, "ep_run_plugin", "ep_run_still")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(importlib.metadata, "entry_points", _entry_points(EP("ep_run_still", "ep_run_plugin")))
    out = tmp_path / "runs"
    assert main(RUN + ["--set", "loop.predictor=ep_run_still", "--out-dir", str(out)]) == 0, capsys.readouterr().err
    (folder,) = list(out.iterdir())
    assert rows_of(folder)[0]["predictor"] == "ep_run_still"
    # eval checks the name before it starts: the entry point counts as known
    from torchprobe.evaluation.config import load_eval_config
    from torchprobe.evaluation.evaluate import check_runnable

    check_runnable(load_eval_config(None, ["loop.predictor=ep_run_still"]))


# --------------------------------------------------------------------------- --help without torch

HELPS = [["--help"], ["run", "--help"], ["eval", "--help"], ["predictors", "--help"], ["predictors", "train", "--help"],
         ["demo", "--help"], ["bench", "--help"]]
HEAVY = ("torch", "numpy", "gymnasium", "highway_env", "yaml", "tqdm")


def _help_imports(prelude: str) -> list:
    code = prelude + textwrap.dedent(f'''
        import contextlib, io, sys
        import torchprobe.cli as cli
        for argv in {HELPS!r}:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
                cli.main(argv)
        print(",".join(m for m in {HEAVY!r} if m in sys.modules))
    ''')
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return [m for m in r.stdout.strip().split(",") if m]


def test_command_line_parsers_import_nothing_heavy():
    """The CLI's own modules, with the package's __init__ left out (see the next test)."""
    stub = ("import sys, types\npkg = types.ModuleType('torchprobe'); pkg.__path__ = ['torchprobe']\n"
            "sys.modules['torchprobe'] = pkg\n")
    assert _help_imports(stub) == []


def test_help_does_not_import_torch():
    assert "torch" not in _help_imports("")
