"""Suite-wide settings: torch computes on one thread, so tests run the same (and as fast) on a quiet
machine and beside another CPU-bound process; tests of thread choice set threads themselves."""

try:
    import torch
except ImportError:  # the torch-free parts of the suite
    pass
else:
    torch.set_num_threads(1)
