"""glibc's allocator kept from unmapping the large tensors of CPU inference after every batch.

glibc serves an allocation above its mmap threshold (dynamic, at most 32 MiB) with a fresh
``mmap`` and returns it with ``munmap`` when freed, so every batch's large activations are new
pages: each 4 KiB page faults in once per batch. At 320x256, batch 8, the decoder's full-resolution
activations are 42 MB each, and the faults dominated every elementwise layer (a bf16 -> fp32 cast
of one took 15 ms instead of 0.9). Raising the mmap and trim thresholds keeps those blocks in the
heap, reused batch after batch. Measured with ``Predictor`` at 320x256, batch 8, 2 threads, full-
width ResNet-18, in separate processes alternated three times each (AMD EPYC with AVX512-BF16):
page faults per batch 15,000-58,000 -> 700-1,500; DepthNet bf16 31-35 -> 43-46 frames/s, PoseNet
73-77 -> 86-93 pairs/s; with PyTorch capped to AVX2 (fp32) DepthNet 9.6-12.8 -> 12.0-15.3.

The cost: up to ``TRIM_THRESHOLD`` of freed heap stays mapped instead of returning to the system
(peak memory is what the live tensors need either way; ``benchmarks/memory.py``). Set
``RECON_MALLOC=default`` to leave the allocator as it is; another allocator (jemalloc, tcmalloc
through ``LD_PRELOAD``) or another C library ignores the call.
"""

from __future__ import annotations

import ctypes
import os
import sys

ENV = "RECON_MALLOC"
MMAP_THRESHOLD = 256 << 20  # bytes: larger allocations are still mapped afresh (glibc caps it lower)
TRIM_THRESHOLD = 256 << 20  # bytes of free heap top kept mapped before glibc returns it
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (malloc.h)
_state: bool | None = None


def tune_for_large_tensors() -> bool:
    """Raise glibc's mmap and trim thresholds, once per process (see the module docstring).
    True when they are set, False where they cannot be (not glibc, ``RECON_MALLOC=default``)."""
    global _state
    if _state is not None:
        return _state
    _state = False
    if os.environ.get(ENV, "").strip().lower() == "default" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others: no glibc, nothing to tune
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _state = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _state
