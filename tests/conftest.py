"""Suite-wide settings."""

import torch

# The suite's small batched ops gain nothing from more threads, and one thread keeps the
# timings steady when another job shares the machine.
torch.set_num_threads(1)
