# @package _global_
# The exact estimator with its amortised option model (the default until 2026-12-20, docs/method.md):
# a span encoder q(z | option) and a basis decoder, each option scored by its ELBO; one noise scale
# for every action dim; options of 10 to 26 steps; no annealing, no length curriculum.
# Measured (docs/results.md): synthetic F1 +-2 0.76 (3 seeds), Lift 0.73, PickPlaceCan 0.41.
model:
  segment_model: amortised
  action_units: shared
  option_length: [10, 26]
loss:
  temperature: 1.0
  length_start: null
optim:
  lr: 1.0e-3
