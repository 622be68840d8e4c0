"""Where a worker process's large allocations come from (Beam-free).

numpy advises the kernel to back arrays of 4 MiB and more with huge pages (madvise), and
pyarrow's default allocator (mimalloc) reserves large OS pages too. On a VM whose huge pages
need compaction that made a fresh worker's first shard read cost seconds of system time, more
when both vCPUs fault at once (`bench/matching_workers.py --contention`; a 12,500-clip shard
read + StoredIndex in a fresh process: 9.5 + 7.1 s system with them, 0.3 + 0.9 s without;
README, "Matching on 2 workers"). Workers that read or build large tables turn both off once,
in their DoFn's setup(); values are the same either way, only where memory comes from changes.
"""

from __future__ import annotations

__all__ = ["set_numpy_huge_pages", "use_small_pages"]


def set_numpy_huge_pages(enabled: bool) -> bool | None:
    """numpy's madvise(MADV_HUGEPAGE) of large arrays on or off (its NUMPY_MADVISE_HUGEPAGE
    switch, which is read only at import); the previous setting, None where numpy has none."""
    try:
        from numpy._core.multiarray import _set_madvise_hugepage
    except ImportError:  # pragma: no cover - numpy < 2 or another platform
        try:
            from numpy.core.multiarray import _set_madvise_hugepage
        except ImportError:
            return None
    return bool(_set_madvise_hugepage(bool(enabled)))


def use_small_pages() -> None:
    """This process's large numpy arrays and Arrow buffers from ordinary pages: numpy's huge-page
    advice off, and Arrow's default memory pool the system allocator (buffers already allocated
    keep their pool)."""
    import pyarrow as pa

    set_numpy_huge_pages(False)
    pa.set_memory_pool(pa.system_memory_pool())
