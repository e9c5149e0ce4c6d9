"""The C allocator tuned for array work: freed memory is kept for reuse, not handed back.

Processing a recording allocates and frees thousands of temporary arrays of a few MB each
(a 2 kHz sequence's (N, 3) increments are 1.6 MB). glibc's malloc serves blocks that
large with mmap, or trims them off its heap when they are freed, so the kernel maps and
zeroes the same memory again at the next allocation: a sixth of the CPU time of
`srt-station process` on a 2 kHz recording went to those page faults. Raising the two
thresholds keeps the freed blocks in the process for the next array; the arrays and
results are the same, only the memory's reuse changes. Other C libraries are left as
they are.
"""

from __future__ import annotations

import ctypes
import sys

#: mallopt parameters (glibc malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

#: Blocks below this are carved from the heap, not mmapped: glibc's largest allowed value
#: on 64-bit (half its 64 MiB per-thread heap); only the compressed file itself is larger.
MMAP_THRESHOLD_BYTES = 32 << 20
#: Freed memory at the top of the heap up to this much is kept instead of trimmed.
TRIM_THRESHOLD_BYTES = 512 << 20


def keep_freed_memory() -> bool:
    """Set glibc's thresholds for this process; False where the C library is not glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)  # the C library this interpreter runs on
        if not hasattr(libc, "gnu_get_libc_version"):
            return False  # musl and others: their mallopt is a stub or absent
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
                and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
