# Monte Carlo lane change (paper Table II): 200 random MC scenes (spawns and the
# agents' φ drawn from the seed), each run by the three planners on the same
# seeds 0-199. Run with:
#   torchprobe eval --preset configs/eval_lane_change.yaml --run-dir runs/mc_lane_change
# and re-run the same command to resume after an interruption.
scene: MC
episodes: 200
first_seed: 0
planners: [cc_mpc, no_probing, probing]
loop: {}                 # predictor (glk_speed), belief, reference: torchprobe/runner/config.py
max_steps: null          # the scene's own duration (25 s)
batch_size: 25           # episodes of one planner per batched planner call
workers: 0               # one process per CPU core
backend: local
metrics: lane_change
planner:                 # the tuned defaults (configs/planner_*.yaml), with two initial guesses:
  guesses: [warm, coast] # the warm start does most of the work in closed loop (same outcomes, half the rows)
