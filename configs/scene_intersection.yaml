# Paper Sec. V-E: the unsignalised intersection (7 vehicles on highway-env's IDM with
# routes) in closed loop: torchprobe run --config configs/scene_intersection.yaml
scene: "intersection"
seeds: "0"
planner:
  name: probing
  guesses: [warm, coast]
  objective:             # the route runs along -y: track along / across it, not in world x / y
    utility: {frame: reference}
