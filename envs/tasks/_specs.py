"""Spec and generator pieces shared by the task envs."""

from __future__ import annotations

import torch
from torchrl.data import Categorical, Composite


def done_spec(batch_size, device) -> Composite:
    """``done``, ``terminated``, ``truncated``: boolean ``[*B, 1]`` each."""
    return Composite({k: Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=device)
                      for k in ("done", "terminated", "truncated")}, shape=batch_size, device=device)


def generator(device, seed) -> torch.Generator:
    """A ``torch.Generator`` on ``device`` seeded with ``seed`` (0 if None)."""
    g = torch.Generator(device=device)
    g.manual_seed(int(seed) if seed is not None else 0)
    return g
