"""Re-make the README's scenario pictures (docs/images/): the five lane-change scenes in
closed loop, probing planner, seed 0, the shipped defaults (as tests/runner/test_outcomes.py).

    .venv/bin/python scripts/readme_pictures.py [--out docs/images]

Writes trajectory_<scene>.png per scene, phi2_scenes.png (φ̂₂ over time, A.1 A.2 B.2) and
A1_probing.gif / A2_probing.gif (the rendered episodes). About a minute on two cores.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from torchprobe.config import PlannerConfig
from torchprobe.report import figures
from torchprobe.report.video import write_gif
from torchprobe.runner import LoopConfig, run_episodes

SCENES = ["A.1", "A.2", "A.3", "B.1", "B.2"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/images")
    out = Path(ap.parse_args().out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = PlannerConfig(name="probing", guesses=("warm", "coast"))
    # one batch, as tests/runner/test_outcomes.py runs them, rendered for the GIFs
    results = run_episodes(SCENES, cfg, seeds=[0] * len(SCENES), max_steps=250, loop=LoopConfig(), record=True,
                           render=True)
    by = dict(zip(SCENES, results))
    for scene, r in by.items():
        figures.save(figures.trajectory_plot(r), out / f"trajectory_{scene.replace('.', '')}.png")
        print(scene, "merged ahead of", r.merged_ahead_of, "behind", r.merged_behind, "at", r.time_to_merge, "s")
    figures.save(figures.phi2_figure([by["A.1"], by["A.2"], by["B.2"]]), out / "phi2_scenes.png")
    for scene in ("A.1", "A.2"):
        write_gif(by[scene].trajectory["frames"], out / f"{scene.replace('.', '')}_probing.gif", fps=10.0)


if __name__ == "__main__":
    main()
