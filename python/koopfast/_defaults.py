"""Defaults shared by the torch-free entry points (the CLI) and the training modules."""

# Networks merged into an RLDK by default (`koopfast train`, `koopfast reproduce`, the training bench):
# on the noisy pendulum, four float32 networks of about 13 s each beat two float64 ones of 26 s (README).
DEFAULT_MEMBERS = 4
