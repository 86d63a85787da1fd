"""Reading and writing EXR files (atomically), with errors that name the file."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import OpenEXR

from .errors import FormatError
from .files import atomic_path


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
