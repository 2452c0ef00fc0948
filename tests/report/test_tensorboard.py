"""The dashboard of a real recorded + rendered closed-loop run (A.2, probing and
no_probing, a few steps) is read back with TensorBoard's own reader: scalars
with the episode's values, belief histograms, figures and the GIF video,
the config text, the hparams table, and the GIF files beside the event files.

Short runs with a small planner budget (the dashboard, not the planning, is
under test); the episodes run once per module.
"""
from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest

pytest.importorskip("matplotlib")
from PIL import Image  # noqa: E402
from tensorboard.backend.event_processing import event_accumulator as ea  # noqa: E402
from tensorboard.plugins.hparams import metadata as hp_metadata  # noqa: E402

from torchprobe.config import BeliefConfig, PlannerConfig  # noqa: E402
from torchprobe.report.tensorboard import tensorboard_command, write_dashboard  # noqa: E402
from torchprobe.runner.closed_loop import ClosedLoop  # noqa: E402
from torchprobe.runner.config import LoopConfig  # noqa: E402

STEPS = 8
EP = "A.2_seed0"
PLANNERS = ("probing", "no_probing")


def cfg(name):
    return PlannerConfig(name=name, iterations=5, guesses=("warm", "coast"))


@pytest.fixture(scope="module")
def results():
    out = []
    for name in PLANNERS:
        loop = ClosedLoop("A.2", cfg(name), LoopConfig(predictor="glk", belief=BeliefConfig(num_particles=32),
                                                    prefill_history=False, settle_time=None),
                          record=True, render=True)
        out.extend(loop.run([0], max_steps=STEPS))
    return out


@pytest.fixture(scope="module")
def dashboard(results, tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("tb")
    rows = [dict(planner=r.planner, metric="success", label="Success", value=float(r.success), lo=0.0, hi=1.0, n=1)
            for r in results]
    files = write_dashboard(log_dir, results, config={p: cfg(p) for p in PLANNERS}, table_rows=rows)
    return log_dir, files


def load(path):
    acc = ea.EventAccumulator(str(path), size_guidance={k: 0 for k in (
        ea.SCALARS, ea.HISTOGRAMS, ea.IMAGES, ea.TENSORS, ea.COMPRESSED_HISTOGRAMS, ea.AUDIO)})
    acc.Reload()
    return acc


def test_runs_and_files(results, dashboard):
    log_dir, files = dashboard
    assert [r.steps for r in results] == [STEPS, STEPS]
    assert set(files.runs) == set(PLANNERS)
    for p in PLANNERS:
        assert files.runs[p] == log_dir / p
        assert any(f.parent == log_dir / p for f in files.event_files)
        assert any(f.parent == log_dir / p / "hparams" for f in files.event_files)
    assert files.command == tensorboard_command(log_dir) == f"tensorboard --logdir {log_dir} --host 127.0.0.1"
    assert files.mp4s or any("mp4" in n for n in files.notes)


def test_scalars(results, dashboard):
    log_dir, _ = dashboard
    for r in results:
        acc = load(log_dir / r.planner)
        tags = acc.Tags()["scalars"]
        for t in ("eval/success", "eval/collision", "eval/success_rate", "eval/mean_speed", "planner/fallbacks",
                  "planner/planner_ms", "timing/planner_ms", "timing/plan_s", "timing/sim_s", f"planner/a/{EP}",
                  f"planner/omega/{EP}", f"planner/candidate/{EP}", f"belief/phi_hat/vehicle1/phi2/{EP}",
                  f"predictor/probs/vehicle1/mode1/{EP}", "eval/min_gap", "planner/safety_interventions",
                  f"planner/safety_intervened/{EP}"):
            assert t in tags, t
        assert acc.Scalars("eval/min_gap")[0].value == pytest.approx(r.min_gap, rel=1e-6)
        assert acc.Scalars("planner/safety_interventions")[0].value == r.safety_interventions
        # inf (never closing in) is left out, like NaN
        assert ("eval/min_ttc" in tags) == np.isfinite(r.min_ttc)
        if np.isfinite(r.min_ttc):
            assert acc.Scalars("eval/min_ttc")[0].value == pytest.approx(r.min_ttc, rel=1e-6)
        (ev,) = acc.Scalars("eval/success")
        assert ev.step == 0 and ev.value == float(r.success)
        assert acc.Scalars("eval/mean_speed")[0].value == pytest.approx(r.mean_speed, rel=1e-6)
        a = acc.Scalars(f"planner/a/{EP}")
        assert [e.step for e in a] == list(range(STEPS))
        np.testing.assert_allclose([e.value for e in a], r.trajectory["controls"][:, 0], rtol=1e-5, atol=1e-6)
        phi = acc.Scalars(f"belief/phi_hat/vehicle2/phi2/{EP}")
        np.testing.assert_allclose([e.value for e in phi], r.phi_mean[:, 1, 1], rtol=1e-5)


def test_histograms(results, dashboard):
    log_dir, _ = dashboard
    acc = load(log_dir / "probing")
    tag = f"belief/vehicle1/phi2/{EP}"
    assert tag in acc.Tags()["histograms"]
    hist = acc.Histograms(tag)
    assert [h.step for h in hist] == list(range(STEPS + 1))
    h = hist[-1].histogram_value
    assert sum(h.bucket) == pytest.approx(32, rel=1e-4)  # weighted counts sum to M
    parts = results[0].trajectory["particles"][-1, 0, :, 1]
    assert h.min == pytest.approx(parts.min(), abs=1e-6) and h.max == pytest.approx(parts.max(), abs=1e-6)


def test_images_and_video(results, dashboard):
    log_dir, files = dashboard
    for r in results:
        acc = load(log_dir / r.planner)
        imgs = acc.Tags()["images"]
        for t in (f"predictor/risk/{EP}", f"belief/phi2/{EP}", f"eval/trajectory/{EP}", f"eval/video/{EP}/frames"):
            assert t in imgs, t
            assert acc.Images(t)[0].encoded_image_string[:4] == b"\x89PNG"
        gif = acc.Images(f"eval/video/{EP}")[0].encoded_image_string
        assert gif[:4] == b"GIF8"
        path = log_dir / r.planner / "videos" / f"{EP}.gif"
        assert path in files.gifs
        with Image.open(path) as im:
            assert im.n_frames == r.steps + 1
            assert im.size == r.trajectory["frames"].shape[2:0:-1]
        H, W = r.trajectory["frames"].shape[1:3]
        annotated = log_dir / r.planner / "videos" / f"{EP}_annotated.gif"
        assert annotated in files.gifs
        with Image.open(annotated) as im:  # each frame above its panel (260 px)
            assert im.size == (W, H + 260) and im.n_frames == r.steps + 1
        with Image.open(io.BytesIO(gif)) as im:  # the logged copy is the annotated one, half size (video_scale)
            assert im.size == (round(W * 0.5), round((H + 260) * 0.5)) and im.n_frames == r.steps + 1


def test_config_text_and_table(dashboard):
    log_dir, _ = dashboard
    for p in PLANNERS:
        acc = load(log_dir / p)
        assert "config/text_summary" in acc.Tags()["tensors"]
        text = acc.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
        assert text.startswith("```yaml") and f"name: {p}" in text
    root = load(log_dir)
    assert "eval/metric_bars" in root.Tags()["images"]
    table = root.Tensors("eval/table/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "| probing | Success |" in table


def test_hparams(dashboard):
    log_dir, _ = dashboard
    alpha3 = {"probing": cfg("probing").objective.alpha3, "no_probing": 0.0}
    for p in PLANNERS:
        acc = load(log_dir / p / "hparams")
        content = acc.PluginTagToContent(hp_metadata.PLUGIN_NAME)
        assert hp_metadata.EXPERIMENT_TAG in content
        ssi = hp_metadata.parse_session_start_info_plugin_data(content[hp_metadata.SESSION_START_INFO_TAG])
        assert ssi.hparams["planner"].string_value == p
        assert ssi.hparams["alpha3"].number_value == alpha3[p]
        assert "hparam/success_rate" in acc.Tags()["scalars"]


def test_without_trajectories(results, tmp_path):
    bare = [dataclasses.replace(r, trajectory=None) for r in results]
    files = write_dashboard(tmp_path, bare, videos=True)
    assert not files.gifs and set(files.runs) == set(PLANNERS)
    acc = load(tmp_path / "probing")
    assert "eval/success" in acc.Tags()["scalars"] and "belief/final_phi2/vehicle1" in acc.Tags()["scalars"]
    assert not acc.Tags()["images"] and not acc.Tags()["histograms"]
    with pytest.raises(ValueError, match="results"):
        write_dashboard(tmp_path, [])


def test_without_matplotlib(results, tmp_path, monkeypatch):
    """Without the plots extra: scalars, histograms and GIF files, no images, a note."""
    from torchprobe.report import tensorboard as tb

    monkeypatch.setattr(tb, "_plots", lambda: (None, "figures and images skipped: no matplotlib"))
    files = write_dashboard(tmp_path, results[:1])
    acc = load(tmp_path / "probing")
    assert not acc.Tags()["images"] and acc.Tags()["histograms"] and files.gifs
    assert any("skipped" in n for n in files.notes)


def test_custom_scalars_layout_shows_every_per_step_curve(results, dashboard):
    """The layout's per-step charts match the tags written (each chart has every
    planner's line), so the custom-scalars page is never empty."""
    import re

    from tensorboard.plugins.custom_scalar import layout_pb2

    log_dir, _ = dashboard
    acc = load(log_dir)
    (event,) = acc.Tensors("custom_scalars__config__")
    layout = layout_pb2.Layout.FromString(event.tensor_proto.string_val[0])
    tags = {p: set(load(log_dir / p).Tags()["scalars"]) for p in PLANNERS}
    (section,) = [c for c in layout.category if c.title == f"per step: {EP}"]
    assert len(section.chart) >= 5
    for chart in section.chart:
        patterns = [re.compile(r) for r in chart.multiline.tag]
        for p in PLANNERS:
            hits = {t for t in tags[p] if any(rx.search(t) for rx in patterns)}
            if chart.title.startswith("information") and p != "probing":
                continue  # no information term without probing
            assert hits, (chart.title, p)
            assert all(t.endswith(EP) for t in hits)
