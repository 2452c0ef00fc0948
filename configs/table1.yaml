# Paper Table I, as printed (the `probing` planner). Known to be mis-scaled for
# this implementation: beta = 0.02 gives a nearly flat barrier and tau = 5 on the
# raw risk scale never fires (r <= 2 p_k <= 2). See docs/design.md, "Defaults vs Table I".
name: probing
objective:
  alpha1: 0.9
  alpha2: 0.9
  alpha3: 0.1
  dt: 0.1
  horizon: 25
  barrier:
    L: 4.0
    beta: 0.02
  info:
    tau: 5.0
    tau_scale: raw
  behaviour:
    rationality: 0.05
  utility:
    q: [1.0, 1.0, 0.5, 1.0]
    r: [0.1, 1.0]
