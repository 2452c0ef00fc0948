# Paper Sec. V-A/V-B scene B.1 in closed loop: torchprobe run --config configs/scene_B1.yaml
scene: "B.1"
seeds: "0"
max_steps: 150
planner:
  name: probing
  guesses: [warm, coast]
