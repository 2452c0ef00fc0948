# The cc_mpc planner with torchprobe's tuned defaults (see docs/planners.md).
name: cc_mpc
