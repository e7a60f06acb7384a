"""Counter-based integer hashing: random numbers that are a pure function of integer keys.

The corruption (a2maml/data/corruption.py) and the budget's random ranking draw from it, so a
frame is corrupted, or ranked, identically whatever batch or device it lands on.
"""
from __future__ import annotations

import torch

_M32 = 0xFFFFFFFF


def hash32(x):
    """Integer hash on int64 tensors holding 32-bit values (no overflow: multiplier < 2**27), or on
    a Python int (the same arithmetic, the same value)."""
    x = x & _M32
    x = (((x >> 16) ^ x) * 0x45D9F3B) & _M32
    x = (((x >> 16) ^ x) * 0x45D9F3B) & _M32
    return (x >> 16) ^ x


def hash_fold(*keys: torch.Tensor | int, h=None):
    """The integer hash of the broadcast keys, folded left to right onto ``h`` (None: start afresh).

    ``hash_fold(*a, *b) == hash_fold(*b, h=hash_fold(*a))``: draws that share leading keys fold
    them once. Integer keys are hashed, and folded while no tensor key has come yet, in Python:
    the same values as the tensor arithmetic (every intermediate stays below 2**63), a few dozen
    fewer tiny tensor operations per draw (the corruption draws several per modality and batch).
    """
    for k in keys:
        if isinstance(k, torch.Tensor) and k.dim() == 0:
            k = int(k)
        if not isinstance(k, int):
            k = torch.as_tensor(k, dtype=torch.int64)
            if isinstance(h, torch.Tensor):
                k = k.to(h.device)
        k = hash32(k ^ 0x5BD1E995)  # hash each key before mixing so neighbouring keys decorrelate
        h = k if h is None else hash32(h ^ ((k + 0x7F4A7C15 + (h << 6) + (h >> 2)) & _M32))
    return h


def to_uniform(h) -> torch.Tensor:
    """A 32-bit hash -> a uniform number in [0, 1) (float32)."""
    return torch.as_tensor(h, dtype=torch.int64).double().div(2.0**32).float()


def hashed_uniform(*keys: torch.Tensor | int) -> torch.Tensor:
    """Uniform [0, 1) numbers, a deterministic function of the broadcast integer keys."""
    return to_uniform(hash_fold(*keys))
