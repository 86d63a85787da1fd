"""The Ward parameter folder: per-texel Ward (1992) parameters, what the ``ward``
Mitsuba BSDF (:mod:`mitsuba_plugin.ward`) renders and what the Ward baselines write."""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FormatError
from .exr import read_channel, read_channels, write_exr
from .files import read_format_json, replace_folder

FORMAT_NAME = "ward-parameter-maps"


@dataclass
class WardMaps:
    """Per-texel Ward parameters, the on-disk input of the ``ward`` Mitsuba BSDF.

    A folder: ``ward.json`` (format, texels), ``albedo.exr`` (RGB), ``ks.exr`` (RGB ρ_s),
    ``alpha.exr`` (channels alpha_u, alpha_v) and ``rotation.exr`` (channel angle, the
    tangent rotation ψ about n, radians). Texel lookup as in :mod:`microfacet.material`.
    """

    albedo: np.ndarray    # (H, W, 3)
    ks: np.ndarray        # (H, W, 3)
    alpha_u: np.ndarray   # (H, W)
    alpha_v: np.ndarray   # (H, W)
    angle: np.ndarray     # (H, W)

    def save(self, folder) -> Path:
        folder = Path(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        h, w = self.angle.shape
        write_exr(tmp / "albedo.exr", {"RGB": self.albedo})
        write_exr(tmp / "ks.exr", {"RGB": self.ks})
        write_exr(tmp / "alpha.exr", {"alpha_u": self.alpha_u, "alpha_v": self.alpha_v})
        write_exr(tmp / "rotation.exr", {"angle": self.angle})
        (tmp / "ward.json").write_text(json.dumps(
            {"format": FORMAT_NAME, "version": 1, "texels": {"width": w, "height": h},
             "brdf": "a_d/pi + ks exp(-tan^2(th_h)(cos^2 phi/au^2 + sin^2 phi/av^2)) / "
                     "(4 pi au av sqrt(cos_i cos_o)), phi from the tangent turned by angle"},
            indent=2) + "\n")
        return replace_folder(tmp, folder)

    @classmethod
    def load(cls, folder) -> "WardMaps":
        folder = Path(folder)
        meta_path = folder / "ward.json"
        meta = read_format_json(meta_path, FORMAT_NAME, None, "Ward parameter file",
                                missing="file is missing (not a Ward parameter folder?)")
        try:
            h, w = int(meta["texels"]["height"]), int(meta["texels"]["width"])
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(meta_path, f"bad or missing field ({e})") from e
        maps = cls(read_channel(folder / "albedo.exr", "RGB", (h, w, 3)),
                   read_channel(folder / "ks.exr", "RGB", (h, w, 3)),
                   *read_channels(folder / "alpha.exr", ("alpha_u", "alpha_v"), (h, w)),
                   read_channel(folder / "rotation.exr", "angle", (h, w)))
        for name in ("albedo", "ks", "alpha_u", "alpha_v", "angle"):
            if not np.all(np.isfinite(getattr(maps, name))):
                raise FormatError(folder, f"{name} map contains NaN or Inf")
        if min(maps.alpha_u.min(), maps.alpha_v.min()) <= 0:
            raise FormatError(folder / "alpha.exr", "roughness must be positive")
        return maps
