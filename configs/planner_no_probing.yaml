# The no_probing planner with torchprobe's tuned defaults (see docs/planners.md).
name: no_probing
