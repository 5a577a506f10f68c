"""Keep the memory that a training step frees for the next step, instead of returning it to the kernel (glibc).

A training step on a CPU allocates its activations and gradients, megabytes each at the paper's sizes (a ``(2, 7936,
256)`` bfloat16 activation of the critics' CQL pass is 8 MB), and frees them at its end. By default glibc's
``malloc`` gives the freed top of its heap back to the kernel once it exceeds the trim threshold (16 MB after 8 MB
chunks: glibc sets it to twice the largest freed ``mmap`` chunk), and serves chunks above its ``mmap`` threshold (at
most 32 MB) with ``mmap`` and ``munmap``. The next step then takes the same memory back one 4 KiB page at a time:
each page is a page fault and is zeroed by the kernel, on the step's time. At the paper's sizes thousands of
faults per CQL update were measured in some processes and none in others (``benchmarks/allocator.py`` counts
them, process by process, with and without this setting; its gain is in :data:`sb3_dora.kernels.KERNELS`).

:func:`retain_freed_memory` raises both thresholds to 1 GiB with ``mallopt``. These are the settings that
``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_`` would give, but made inside the running process:
environment variables set after the process has started reach no allocator. The process then keeps the
memory of its largest step and reuses it. Its resident memory stays at that high-water mark instead of
shrinking between steps (``benchmarks/allocator.py`` gives both peaks).

DORA and Prompt-DT call it when they start training on a CPU, once per process. It changes nothing, and
:func:`retain_freed_memory` returns ``False``, in these cases:

- ``SB3_DORA_RETAIN_FREED_MEMORY=0``, or ``SB3_DORA_KERNELS_OFF`` naming ``retain_freed_memory``;
- the user's own allocator settings (any ``MALLOC_*`` variable, ``GLIBC_TUNABLES`` naming ``glibc.malloc``,
  or an ``LD_PRELOAD`` such as jemalloc or tcmalloc);
- a C library without ``mallopt`` (macOS, Windows, musl).
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Callable

from sb3_dora import kernels

#: ``mallopt`` parameters (glibc's ``malloc.h``).
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

#: Chunks below this are served from the heap and kept there: well above the largest tensor of a paper-size step.
RETAINED_BYTES = 1 << 30

#: The environment variable that turns it off (``0``).
OPT_OUT = "SB3_DORA_RETAIN_FREED_MEMORY"

_applied: bool | None = None  # the answer of the first call in this process


def user_allocator_settings(environ: dict[str, str] | None = None) -> str | None:
    """:return: the environment variable that shows the user configured the C allocator, or None.

    :param environ: the environment to read (default ``os.environ``)
    """
    environ = os.environ if environ is None else environ
    for name in sorted(environ):
        if name.startswith("MALLOC_"):
            return name
    if "glibc.malloc" in environ.get("GLIBC_TUNABLES", ""):
        return "GLIBC_TUNABLES"
    if environ.get("LD_PRELOAD", "").strip():
        return "LD_PRELOAD"
    return None


def glibc_mallopt() -> Callable[[int, int], int] | None:
    """
    :return: glibc's ``mallopt`` (``(param, value) -> 1 on success``), or None where the C library is not glibc
        (macOS, Windows; musl has ``mallopt`` as a no-op and no ``gnu_get_libc_version``)
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018  (glibc only)
    except (OSError, AttributeError):
        return None
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return mallopt


def retain_freed_memory() -> bool:
    """Keep freed memory in this process for reuse, so that a training step does not fault its pages back in.

    It does so by raising glibc's ``mmap`` and trim thresholds to :data:`RETAINED_BYTES` (see the module's
    docstring). It acts once per process: later calls return the first call's answer.

    :return: whether the thresholds are now raised in this process. False with ``SB3_DORA_RETAIN_FREED_MEMORY=0``,
        with the user's own allocator settings, or where the C library has no ``mallopt``.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    off = os.environ.get(OPT_OUT, "1").strip() == "0" or not kernels.enabled("retain_freed_memory")
    if off or user_allocator_settings() is not None:
        return _applied
    mallopt = glibc_mallopt()
    if mallopt is None:
        return _applied
    # The mmap threshold first: setting either value fixes both, and a trim threshold alone would leave the
    # mmap threshold at its 128 KiB start, so that every large tensor would be mmapped and faulted in. glibc
    # versions that cap the mmap threshold at 32 MiB (half their largest arena heap) refuse 1 GiB: then 32 MiB.
    if not (mallopt(M_MMAP_THRESHOLD, RETAINED_BYTES) or mallopt(M_MMAP_THRESHOLD, 32 << 20)):
        return _applied
    _applied = bool(mallopt(M_TRIM_THRESHOLD, RETAINED_BYTES))
    return _applied
