# Paper Sec. V-A/V-B scene A.3 in closed loop: torchprobe run --config configs/scene_A3.yaml
scene: "A.3"
seeds: "0"
max_steps: 150
planner:
  name: probing
  guesses: [warm, coast]
