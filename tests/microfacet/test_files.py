"""microfacet.files: new memory maps reserve their disk blocks, and a full disk is an
error that names the file (of a map, or of an atomic write)."""
from __future__ import annotations

import errno
import os

import numpy as np
import pytest

from microfacet.files import new_memmap, write_npz_atomic


def _full(*a, **k):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_new_memmap_reserves_its_blocks_and_a_full_disk_names_the_file(tmp_path, monkeypatch):
    """A new map's blocks are reserved when it is made (a page written into a sparse file
    on a full disk is a SIGBUS, not an error); a reservation that does not fit is an
    OSError naming the file."""
    a = new_memmap(tmp_path / "a.npy", np.float32, (256, 1024))
    st = os.stat(tmp_path / "a.npy")
    assert st.st_blocks * 512 >= st.st_size >= a.nbytes
    a[:] = 1.0
    a.flush()
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), 1.0)
    monkeypatch.setattr(os, "posix_fallocate", _full)
    with pytest.raises(OSError, match="No space left") as e:
        new_memmap(tmp_path / "b.npy", np.float32, (16, 16))
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(tmp_path / "b.npy")


def test_a_full_disk_in_an_atomic_write_names_the_file_and_leaves_the_old_one(tmp_path, monkeypatch):
    path = write_npz_atomic(tmp_path / "c.npz", x=np.arange(3))
    monkeypatch.setattr(np, "savez", _full)
    with pytest.raises(OSError, match="No space left") as e:
        write_npz_atomic(path, x=np.arange(5))
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(path)
    with np.load(path) as z:
        np.testing.assert_array_equal(z["x"], np.arange(3))
    assert [p.name for p in tmp_path.iterdir()] == ["c.npz"]      # no temporary left
