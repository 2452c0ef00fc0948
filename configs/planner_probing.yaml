# The probing planner with torchprobe's tuned defaults (see docs/planners.md).
name: probing
