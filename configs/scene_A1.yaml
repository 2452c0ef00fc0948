# Paper Sec. V-A/V-B scene A.1 in closed loop: torchprobe run --config configs/scene_A1.yaml
scene: "A.1"
seeds: "0"
max_steps: 150
planner:
  name: probing
  guesses: [warm, coast]
