# @package _global_
# The exact estimator with pi as a mixture of linear-Gaussian movement primitives (docs/method.md):
# boundaries, primitive types and their parameters all inferred exactly; option lengths from the data.
# Measured (docs/results.md): synthetic F1 +-2 0.94 (3 seeds) against the default's 0.76, but the
# scripted Lift phases are not found (F1 +-2 0.0, 3 seeds) - not the default for that reason.
model:
  estimator: exact
  segment_model: primitives
  option_length: auto
optim:
  lr: 3.0e-3
