"""Process-wide CPU settings that change speed, never results: how the C allocator hands memory back.

A training step on the quick preset allocates and frees tensors of several MB hundreds of times
(the BEV encoder's activations and gradients at 64 x 48 cells for 128 clouds are 19 MB each). With
glibc's defaults a block that large is taken from the kernel with mmap and given back on free, so
every step touches fresh pages and pays a page fault per 4 KiB, which on this project's VM costs
about a sixth of the step (docs/benchmarks.md). ``trainer.allocator=reuse`` (the
default) tells glibc to serve such blocks from its heap and keep freed memory for the next step:
the same numbers, computed in the memory the last step used. ``system`` leaves glibc's defaults.
PyTorch's CPU performance guide reaches the same end by preloading jemalloc or tcmalloc; this needs
no extra library. On a C library without ``mallopt`` (macOS, musl) both settings are the same.
"""
from __future__ import annotations

import ctypes
import ctypes.util

ALLOCATORS = ("reuse", "system")

# glibc's mallopt parameters (malloc.h) and the values ``reuse`` sets
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_REUSE = {
    _M_MMAP_THRESHOLD: 32 << 20,  # blocks up to 32 MiB (glibc's largest setting) come from the heap
    _M_TRIM_THRESHOLD: 1 << 30,  # freed memory at the heap's top is returned only beyond 1 GiB
    _M_TOP_PAD: 256 << 20,  # the heap grows 256 MiB at a time (address space; pages cost when touched)
}


def check_allocator(mode: str) -> str:
    if mode not in ALLOCATORS:
        raise ValueError(f"trainer.allocator={mode!r}; choose from {list(ALLOCATORS)} (docs/benchmarks.md)")
    return mode


def configure_allocator(mode) -> bool:
    """Apply ``trainer.allocator`` to this process; True when glibc took the ``reuse`` settings.

    ``mode``: "reuse" or "system", or a run's config, whose ``trainer.allocator`` is read (a run
    from before the key gets its default). Call it once at the start of a command (training,
    evaluation, driving, benchmarks); it affects later allocations only, and ``system`` does not
    undo an earlier ``reuse`` in the same process.
    """
    if not isinstance(mode, str):
        from omegaconf import OmegaConf

        from .config import TrainerConfig  # deferred: config imports hydra, the allocator must not need it
        mode = OmegaConf.select(mode, "trainer.allocator", default=TrainerConfig.allocator)
    if check_allocator(mode) == "system":
        return False
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc: nothing to tune
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in _REUSE.items())
