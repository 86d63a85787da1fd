"""Writing files and folders atomically (a temporary name, then a rename), and reading the
JSON header that names each of our folder formats."""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .errors import FormatError


def read_format_json(path, format_name: str, version: int | None, what: str,
                     missing: str = "file is missing") -> dict:
    """The JSON header of one of our folders (material.json, manifest.json, ward.json),
    checked: present (else ``missing``), valid JSON, of format ``format_name`` (else
    "not a ``what``") and, if given, of ``version``. Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, missing)
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise FormatError(path, f"not valid JSON ({e})") from e
    fmt = d.get("format") if isinstance(d, dict) else None
    if fmt != format_name:
        raise FormatError(path, f"not a {what} (format {fmt!r})")
    if version is not None and d.get("version") != version:
        raise FormatError(path, f"unknown {what} version {d.get('version')!r} "
                                f"(this build reads version {version})")
    return d


def atomic_path(path: Path):
    """A temporary name beside ``path`` (same file system, so os.replace is atomic)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


def write_atomic(path, write) -> Path:
    """``write(f)`` into a temporary binary file beside ``path``, then rename it to
    ``path``: a crash never leaves ``path`` half-written. An OSError of the write names
    ``path`` (a full disk, for one)."""
    path = Path(path)
    tmp = atomic_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except OSError as e:
        raise _naming(e, path) from e
    finally:
        tmp.unlink(missing_ok=True)
    return path


def new_memmap(path, dtype, shape) -> np.memmap:
    """A new .npy file at ``path`` mapped for writing (``np.lib.format.open_memmap``),
    its blocks reserved on disk at once: pages written into a sparse file on a full
    disk kill the process with SIGBUS, where a reservation that does not fit raises an
    OSError (naming ``path``) before anything is written."""
    path = Path(path)
    try:
        a = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
        if hasattr(os, "posix_fallocate") and path.stat().st_size:
            fd = os.open(path, os.O_RDWR)
            try:
                os.posix_fallocate(fd, 0, path.stat().st_size)
            finally:
                os.close(fd)
    except OSError as e:
        raise _naming(e, path) from e
    return a


def _naming(e: OSError, path: Path) -> OSError:
    """``e`` with ``path`` as its file name where it names none (an error of a write to
    an open file object, such as a full disk's, carries no name)."""
    return e if e.filename else type(e)(e.errno, e.strerror, str(path))


def write_text_atomic(path, text: str) -> Path:
    """``text`` (UTF-8) to ``path``, atomically (:func:`write_atomic`)."""
    return write_atomic(path, lambda f: f.write(text.encode("utf-8")))


def write_npz_atomic(path, **arrays) -> Path:
    """``np.savez`` of ``arrays`` to ``path``, atomically (:func:`write_atomic`)."""
    return write_atomic(path, lambda f: np.savez(f, **arrays))


def replace_folder(tmp: Path, folder: Path) -> Path:
    """Swap a fully written folder ``tmp`` in for ``folder``: the old one is moved aside
    first and removed only once the new one is in place, so a crash never leaves
    ``folder`` half-written."""
    tmp, folder = Path(tmp), Path(folder)
    old = folder.with_name(f".{folder.name}.old-{os.getpid()}")
    if folder.exists():
        os.replace(folder, old)
    os.replace(tmp, folder)
    if old.exists():
        shutil.rmtree(old)
    return folder
