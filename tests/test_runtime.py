"""trainer.allocator (a2maml/runtime.py): glibc keeps freed memory for reuse; speed only, never results."""
from __future__ import annotations

import ctypes
import ctypes.util
import platform

import pytest
import torch
from omegaconf import OmegaConf

from a2maml.runtime import configure_allocator
from tests.conftest import compose_config
from trainers.checks import check_run_config
from a2maml.identity import fingerprint


def _glibc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "mallinfo2") else None
    except OSError:
        return None


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def test_unknown_allocator_is_refused_naming_the_key():
    with pytest.raises(ValueError, match="trainer.allocator='jemalloc'"):
        configure_allocator("jemalloc")
    with pytest.raises(ValueError, match="trainer.allocator"):
        check_run_config(compose_config(["trainer.allocator=tcmalloc"]))
    assert configure_allocator("system") is False  # glibc's defaults: nothing is set


def test_allocator_does_not_change_the_fingerprint():
    """A speed setting: a run trained with either value is the same result (skip_done, resume and
    the checkpoint check find it), and a run from before the key reads as the default."""
    reuse, system = compose_config([]), compose_config(["trainer.allocator=system"])
    assert reuse.trainer.allocator == "reuse"
    assert fingerprint(reuse) == fingerprint(system)
    old = OmegaConf.create(OmegaConf.to_container(reuse))
    del old.trainer["allocator"]
    assert fingerprint(old) == fingerprint(reuse)


@pytest.mark.skipif(platform.system() != "Linux" or _glibc() is None, reason="glibc's mallopt and mallinfo2")
def test_reuse_serves_large_tensors_from_the_heap():
    """With ``reuse`` a 20 MB tensor (a BEV activation of a training batch) comes from glibc's heap,
    not from a fresh mmap whose pages fault in on every step."""
    libc = _glibc()
    libc.mallinfo2.restype = _MallInfo2
    assert configure_allocator(OmegaConf.create({"trainer": {}})) is True  # a run without the key: the default, reuse
    before = libc.mallinfo2().hblkhd
    x = torch.empty(5 << 20)  # 20 MiB of float32
    x.fill_(1.0)
    assert libc.mallinfo2().hblkhd - before < (1 << 20)  # not an mmapped block
    del x
