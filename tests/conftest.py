"""Test-session settings."""

import torch

# Tiny test models are dominated by thread start-up and OpenMP spin-waits: one thread is
# 10-100x faster for them, and keeps the suite's time stable on a busy 2-core machine.
torch.set_num_threads(1)
