# Paper Sec. V-E: the unsignalised intersection (7 vehicles on highway-env's IDM with
# routes) in closed loop: torchprobe run --config configs/scene_intersection.yaml
scene: "intersection"
seeds: "0"
planner:
  name: probing
  guesses: [warm, coast]
  objective:             # the route runs along -y: track along / across it, not in world x / y
    utility: {frame: reference}
    alpha2: 20           # safety x2 with the progress price below (seeds 0-23, probing: 14 of 24 across,
                         # 2 collisions, 8 timeouts; without both 6 / 2 / 16)
    barrier: {L: 6}      # keep 6 sigma, not 4: the probing planners' collisions came at 3.2-3.5 m centre to
                         # centre, bodies touching at an angle (probing, its 6 collision seeds + 6 others:
                         # 1 collision, 8 across; L 4: 6 / 4; L 8: 0 / 8, but 3 of 12 across on seeds 12-24)
loop:
  reference:
    progress_weight: 2     # [cost/m] standing still at the "stop" candidate is otherwise free: the ego waited to the time limit
    switch_cost: 0         # the go / slow / stop choice was measured without the lane change's hysteresis
