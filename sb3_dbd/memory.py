"""
Reuse of freed CPU memory between training steps (glibc's ``malloc``).

A training step allocates and frees the same large tensors every time: the float copy of the image batch, the
convolution activations and their gradients, tens of MB each. glibc serves blocks above its mmap threshold (128 KiB
to 32 MiB, adjusted at run time) with a fresh ``mmap`` and returns them to the operating system on ``free``, so every
step touches new pages and the kernel handles a page fault for each 4 KiB of them. :func:`keep_freed_memory` makes
``malloc`` take every block from its heap and keep freed memory there, so later steps reuse pages that are already
mapped. The values computed are unchanged; the process keeps its peak memory instead of returning it.
"""

import ctypes
import ctypes.util
import platform

__all__ = ["keep_freed_memory"]

# mallopt() parameters of glibc's <malloc.h>.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
# glibc's defaults (mallopt(3)); setting a threshold also turns off its run-time adjustment.
_DEFAULT_TRIM_THRESHOLD = 128 * 1024
_DEFAULT_MMAP_THRESHOLD = 128 * 1024
_DEFAULT_MMAP_MAX = 65536
# Free memory kept at the top of the heap before it is given back: the largest value mallopt takes (an int).
_KEPT_TRIM_THRESHOLD = 2**31 - 1


def _glibc() -> ctypes.CDLL | None:
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")


def keep_freed_memory(keep: bool = True) -> bool:
    """
    Make glibc's ``malloc`` keep freed memory for reuse (``keep=True``), or restore its defaults (``keep=False``).

    With ``keep=True`` no block is served by ``mmap`` (``M_MMAP_MAX = 0``) and up to 2 GiB of free memory stays in the
    heap (``M_TRIM_THRESHOLD``), so the large tensors of one training step reuse the pages of the previous one instead
    of faulting in new ones. This applies to the whole process, for every library in it.

    :param keep: Keep freed memory (``True``) or return to glibc's default thresholds (``False``).
    :return: Whether the setting was applied: ``False`` where the C library is not glibc (macOS, Windows, musl).
    """
    libc = _glibc()
    if libc is None:
        return False
    if keep:
        settings = ((_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, _KEPT_TRIM_THRESHOLD))
    else:
        settings = (
            (_M_MMAP_MAX, _DEFAULT_MMAP_MAX),
            (_M_MMAP_THRESHOLD, _DEFAULT_MMAP_THRESHOLD),
            (_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD),
        )
    applied = all(libc.mallopt(parameter, value) == 1 for parameter, value in settings)
    if not keep:
        libc.malloc_trim(0)  # give back what was kept
    return applied
