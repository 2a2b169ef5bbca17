import torch

# one thread on purpose: torch's default count is 5-25x slower for this work on 2 cores
torch.set_num_threads(1)
