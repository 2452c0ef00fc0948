#!/usr/bin/env bash
# Set up (first time only) and run torchprobe's main job on the embedded default
# config: the lane-change scene A.2 with the probing planner in closed loop, which
# leaves a dashboard, a GIF and a summary table under runs/. Extra arguments go to
# `torchprobe run` (e.g. --scene A.1, --set planner.name=no_probing).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh plots  # figures and the GIF
exec .venv/bin/torchprobe run "$@"
