"""The allocator setting that keeps a training step's multi-MB activations on the heap."""

from __future__ import annotations

_ALLOCATOR_TUNED = False


def tune_allocator() -> None:
    """Let glibc keep freed multi-MB blocks for reuse instead of unmapping them (process-wide).

    A CQL step allocates and frees activations of several MB each (E x B(3n+1) x hidden).
    Above glibc's mmap threshold every such block is mmapped, page-faulted on first touch and
    unmapped again when freed, on every step: measured here, a quarter of a bf16 step. Raising
    the mmap and trim thresholds keeps them on the heap (the process's RSS then stays at its
    peak instead of shrinking between steps). Idempotent; a no-op off glibc.
    """
    global _ALLOCATOR_TUNED
    if _ALLOCATOR_TUNED:
        return
    _ALLOCATOR_TUNED = True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    mallopt(m_mmap_threshold, 1 << 30)
    mallopt(m_trim_threshold, 1 << 30)
