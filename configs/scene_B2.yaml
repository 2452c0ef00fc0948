# Paper Sec. V-A/V-B scene B.2 in closed loop: torchprobe run --config configs/scene_B2.yaml
scene: "B.2"
seeds: "0"
max_steps: 150
planner:
  name: probing
  guesses: [warm, coast]
