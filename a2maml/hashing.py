"""Counter-based integer hashing: random numbers that are a pure function of integer keys.

The corruption (a2maml/data/corruption.py) and the budget's random ranking draw from it, so a
frame is corrupted, or ranked, identically whatever batch or device it lands on.
"""
from __future__ import annotations

import torch

_M32 = 0xFFFFFFFF


def hash32(x: torch.Tensor) -> torch.Tensor:
    """Integer hash on int64 tensors holding 32-bit values (no overflow: multiplier < 2**27)."""
    x = x & _M32
    x = (((x >> 16) ^ x) * 0x45D9F3B) & _M32
    x = (((x >> 16) ^ x) * 0x45D9F3B) & _M32
    return (x >> 16) ^ x


def hashed_uniform(*keys: torch.Tensor | int) -> torch.Tensor:
    """Uniform [0, 1) numbers, a deterministic function of the broadcast integer keys."""
    h = None
    for k in keys:
        k = torch.as_tensor(k, dtype=torch.int64)
        if h is not None:
            k = k.to(h.device)
        k = hash32(k ^ 0x5BD1E995)  # hash each key before mixing so neighbouring keys decorrelate
        h = k if h is None else hash32(h ^ ((k + 0x7F4A7C15 + (h << 6) + (h >> 2)) & _M32))
    return h.double().div(2.0**32).float()
