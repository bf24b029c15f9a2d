# Crossroads profile (session 17, docs/synth.md "A street with a crossroads"): the default with one
# change, the outdoor route. Every outdoor drive turns left or right at a crossroads (85-94 deg, at
# most 15-20 deg/s) instead of driving one straight street. It changes the data, so it runs as a
# DVC experiment (or in a worktree with this key in params.yaml), not through tools/run_profile.py:
#   dvc exp run $(python tools/apply_profile.py profiles/crossing.yaml --exp-args)
# Measured at the default budget over seeds 0-2 (docs/training.md "A route with a crossroads"):
# val AbsRel 0.2697 +- 0.0105 against the layout prior's 0.2338; test ATE above constant
# velocity's, while the alignment's rotation with a constant step beats constant velocity by a
# third. Indoor data and results are unchanged.
synth:
  street: crossing
