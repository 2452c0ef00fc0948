# Paper Sec. V-A/V-B scene A.1 in closed loop: torchprobe run --config configs/scene_A1.yaml
scene: "A.1"
seeds: "0"
max_steps: 250                 # 25 s, the A scenes' duration (A.3 merges at 18 s)
planner:
  name: probing
  guesses: [warm, coast]
