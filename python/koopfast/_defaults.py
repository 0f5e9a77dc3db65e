"""Defaults shared by the torch-free entry points (the CLI) and the training modules."""

# Networks merged into an RLDK by default (`koopfast train`, `koopfast reproduce`, the training bench):
# on the noisy pendulum two beat one network of the same budget; four float32 ones were no clearer
# gain, at four times the merged model's cost per step (docs/training.md, "Ensembles").
DEFAULT_MEMBERS = 2
