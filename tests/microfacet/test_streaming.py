"""microfacet.streaming: chunks copied out of .npy memory maps and their pages let go,
the data intact in the file (written pages included), other arrays left alone."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from microfacet.streaming import read_rows, release


def _resident_mib(path) -> float:
    """Resident MiB of the mappings of ``path`` in this process (/proc/self/smaps)."""
    total, inside = 0, False
    with open("/proc/self/smaps") as f:
        for line in f:
            parts = line.split()
            if parts and "-" in parts[0] and len(parts) >= 5:
                inside = line.rstrip().endswith(str(path))
            elif inside and line.startswith("Rss:"):
                total += int(parts[1])
    return total / 1024


linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/smaps")


@linux_only
def test_read_rows_copies_and_lets_the_pages_go(tmp_path):
    p = tmp_path / "a.npy"
    data = np.arange(4096 * 1024, dtype=np.float32).reshape(4096, 1024)
    np.save(p, data)
    a = np.load(p, mmap_mode="r")
    chunks = [read_rows(a, i, i + 512, np.float64) for i in range(0, 4096, 512)]
    assert all(c.dtype == np.float64 and not isinstance(c, np.memmap) and c.base is None for c in chunks)
    np.testing.assert_array_equal(np.concatenate(chunks), data)
    assert _resident_mib(p) < 2                          # 16 MiB read, at most a few pages left
    np.asarray(a).sum()
    assert _resident_mib(p) > 8
    release(a)
    assert _resident_mib(p) < 1


@linux_only
def test_released_writes_reach_the_file(tmp_path):
    p = tmp_path / "w.npy"
    a = np.lib.format.open_memmap(p, "w+", np.float32, (2048, 1024))
    for i in range(0, 2048, 256):
        a[i:i + 256] = i
        release(a[i:i + 256])
    assert _resident_mib(p) < 2
    np.testing.assert_array_equal(a[:, 0], np.repeat(np.arange(0, 2048, 256), 256))   # mapped in again
    del a
    np.testing.assert_array_equal(np.load(p)[::256, -1], np.arange(0, 2048, 256))


def test_plain_arrays_and_copy_on_write_maps_are_left_alone(tmp_path):
    x = np.arange(12.0).reshape(4, 3)
    assert read_rows(x, 1, 3) is not None and np.shares_memory(read_rows(x, 1, 3), x)
    assert not np.shares_memory(read_rows(x, 1, 3, copy=True), x)
    release(x)
    release([1, 2, 3])
    p = tmp_path / "c.npy"
    np.save(p, np.zeros((1024, 1024), np.float32))
    c = np.load(p, mmap_mode="c")
    c[:] = 5.0                                # private changes, which MADV_DONTNEED would drop
    release(c)
    assert float(c.min()) == 5.0 and float(np.load(p).max()) == 0.0
