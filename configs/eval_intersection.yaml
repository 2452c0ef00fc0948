# Monte Carlo intersection (paper Table III): 200 random intersection scenes,
# each run by the three planners on the same seeds 0-199. Run with:
#   torchprobe eval --preset configs/eval_intersection.yaml --run-dir runs/mc_intersection
# The scene name must be known to torchprobe.envs.make_env when the run starts.
scene: intersection_mc
episodes: 200
first_seed: 0
planners: [cc_mpc, no_probing, probing]
loop:                    # predictor (glk_speed), belief, reference: torchprobe/runner/config.py
  reference:
    progress_weight: 2     # [cost/m] standing still at the "stop" candidate is otherwise free: the ego waited to the time limit
    switch_cost: 0         # the go / slow / stop choice was measured without the lane change's hysteresis
max_steps: null          # the scene's own duration
batch_size: 25
workers: 0
backend: local
metrics: intersection
planner:                 # the tuned defaults (configs/planner_*.yaml), with two initial guesses:
  guesses: [warm, coast] # the warm start does most of the work in closed loop (same outcomes, half the rows)
  objective:             # the route runs along -y: track along / across it, not in world x / y
    utility: {frame: reference}
    alpha2: 20           # safety x2 with the progress price below (seeds 0-23, probing: 14 of 24 across,
                         # 2 collisions, 8 timeouts; without both 6 / 2 / 16)
    barrier: {L: 6}      # keep 6 sigma, not 4: the probing planners' collisions came at 3.2-3.5 m centre to
                         # centre, bodies touching at an angle (probing, its 6 collision seeds + 6 others:
                         # 1 collision, 8 across; L 4: 6 / 4; L 8: 0 / 8, but 3 of 12 across on seeds 12-24)
