"""`torchprobe run`: a real closed-loop run writes its folder, results, summary, dashboard and GIF."""
import json

import pytest
import yaml
from PIL import Image

from torchprobe.cli import main
from torchprobe.run_command import parse_seeds


def test_parse_seeds():
    assert parse_seeds("0") == [0]
    assert parse_seeds("0-2,10") == [0, 1, 2, 10]
    with pytest.raises(ValueError, match="expected N"):
        parse_seeds("a-3")


def test_run_writes_results_config_and_report(tmp_path, capsys):
    rc = main(["run", "--scene", "A.1", "--set", "planner.iterations=2", "--set", "planner.name=no_probing",
               "--set", "planner.guesses=[warm]", "--max-steps", "3", "--seeds", "0-1", "--out-dir", str(tmp_path)])
    assert rc == 0
    (folder,) = list(tmp_path.iterdir())
    assert folder.name.startswith("A1__no_probing__0__")
    rows = [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in rows) == [0, 1]
    assert all(r["steps"] == 3 and r["collision"] is False for r in rows)
    cfg = yaml.safe_load((folder / "config.yaml").read_text())
    assert cfg["planner"]["name"] == "no_probing" and cfg["planner"]["iterations"] == 2
    assert cfg["scene"] == "A.1" and cfg["loop"]["predictor"] == "glk_speed"
    out = capsys.readouterr().out
    assert "results.jsonl" in out and "tensorboard --logdir" in out
    summary = (folder / "summary.md").read_text()
    assert "Success" in summary and "Time to merge" in summary and "Time to cross" not in summary
    gifs = sorted((folder / "tensorboard").rglob("*.gif"))
    assert [g.name for g in gifs] == ["A.1_seed0.gif", "A.1_seed0_annotated.gif"]  # video_episodes = 1: first seed
    assert Image.open(gifs[0]).n_frames == Image.open(gifs[1]).n_frames == 4
    assert list((folder / "tensorboard").rglob("events.out.tfevents.*"))
    assert {p.name for p in (folder / "figures").iterdir()} == {"trajectory.png", "risk.png", "phi2.png"}


def test_run_rejects_unknown_key(tmp_path, capsys):
    rc = main(["run", "--set", "planner.iteratons=2", "--out-dir", str(tmp_path)])
    assert rc == 2
    assert "iterations" in capsys.readouterr().err  # did-you-mean names the right key
    assert not list(tmp_path.iterdir())


def test_print_config_resolves_presets(capsys):
    assert main(["run", "--config", "configs/scene_A3.yaml", "--print-config"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["scene"] == "A.3" and cfg["planner"]["name"] == "probing"


def test_summary_numbers_vehicles_from_one():
    from torchprobe.run_command import format_summary

    row = dict(seed=0, success=True, collision=False, time_to_merge=7.0, merged_ahead_of=1, merged_behind=-1,
               phi_mean=[[[0.3, 0.4, 0.2], [0.3, 0.9, 0.2]]], min_distance=5.0, fallbacks=0, planner_ms=80.0)
    line = format_summary([row]).splitlines()[-1]
    assert "| vehicle 2 | - |" in line  # agent index 1 is vehicle 2, as in the figures and the dashboard
