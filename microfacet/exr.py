"""Reading and writing EXR files, atomically, with errors that name the file."""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import OpenEXR


class FormatError(ValueError):
    """A file of ours is missing or malformed; the message names the file and the defect."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)
        self.problem = problem

    def __reduce__(self):          # picklable as raised: from a worker process to its parent
        return type(self), (self.path, self.problem)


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
    ``path``: a crash never leaves ``path`` half-written."""
    path = Path(path)
    tmp = atomic_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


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


def write_exr(path, channels: dict[str, np.ndarray], header: dict | None = None) -> None:
    """Write channels to ``path`` through a temporary file, so a crash leaves no torn file.

    Float arrays are stored as 32-bit float, integer arrays as UINT; an (H, W, 3) array
    under the name "RGB" becomes the channels R, G, B.
    """
    path = Path(path)
    out = {}
    for name, a in channels.items():
        a = np.asarray(a)
        if np.issubdtype(a.dtype, np.integer) or a.dtype == bool:
            out[name] = np.ascontiguousarray(a.astype(np.uint32))
        else:
            out[name] = np.ascontiguousarray(a.astype(np.float32))
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    hdr.update(header or {})
    tmp = atomic_path(path)
    try:
        with OpenEXR.File(hdr, out) as f:
            f.write(str(tmp))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_exr(path) -> tuple[dict[str, np.ndarray], dict]:
    """Channels (an "RGB" entry of shape (H, W, 3) where R, G, B exist) and the header."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file is missing")
    try:
        with OpenEXR.File(str(path)) as f:
            channels = {k: np.array(v.pixels) for k, v in f.channels().items()}
            header = dict(f.header())
    except Exception as e:  # OpenEXR raises plain Exceptions for corrupt data
        raise FormatError(path, f"not a readable EXR file ({e})") from e
    return channels, header


def read_channels(path, names, shape: tuple | None = None) -> tuple[np.ndarray, ...]:
    """Named channels (or "RGB") of one file, each checked for presence and shape."""
    channels, _ = read_exr(path)
    out = []
    for name in names:
        if name not in channels:
            raise FormatError(path, f"has no channel {name!r} (found {', '.join(sorted(channels))})")
        a = channels[name]
        if shape is not None and tuple(a.shape) != tuple(shape):
            raise FormatError(path, f"channel {name!r} has shape {a.shape}, expected {tuple(shape)}")
        out.append(a)
    return tuple(out)


def read_channel(path, name: str, shape: tuple | None = None) -> np.ndarray:
    """One named channel (or "RGB"), checked for presence and shape."""
    return read_channels(path, [name], shape)[0]
