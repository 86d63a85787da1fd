"""The material folder: the one on-disk form of a fitted or tabulated material.

    material.json     format, version, NDF grid, texel resolution, conventions, provenance
    ndf.exr           the K NDF tables stacked: channel D, shape (K·n_theta, n_phi);
                      optional channels observed / synthesized (1 = bin measured /
                      filled by synthesis)
    index.exr         per texel: NDF index into the K tables (UINT channel "index")
    rotation.exr      per texel: rotation angle about n, radians (channel "angle")
    ks.exr            per texel: specular reflectance k_s (RGB)
    eta.exr           per texel: index of refraction η ≥ 1 (channel "eta")
    albedo.exr        per texel: diffuse albedo a_d (RGB)
    coverage.exr      per texel: fraction of NDF bins observed (channel "coverage")
    confidence.exr    optional, per texel: synthesis confidence in [0, 1]
    quality.exr       optional, per texel: the fit's relative residual on its own samples
                      (channel "residual") and what the data could not determine (UINT
                      channel "flags", the bits of :data:`FIT_FLAGS`)

Texel (row, col) covers uv ∈ [col/W, (col+1)/W) × [row/H, (row+1)/H), row 0 being the
first row of each EXR (Mitsuba's bitmap convention). The NDF of texel x is
D_x(h) = D_{index(x)}(R_z(−angle(x)) h). See docs/method.md §2-3 for the model.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import FormatError
from .exr import read_channel, read_channels, read_exr, write_exr
from .files import read_format_json, replace_folder
from .grid import NDFGrid
from .streaming import read_rows

FORMAT_NAME = "tabulated-microfacet-material"
FORMAT_VERSION = 1

CONVENTIONS = {
    "frame": "n = +z, s = +x along the mesh tangent dp/du, t = +y",
    "texel_lookup": "col = floor(u W), row = floor(v H); row 0 is the first EXR row",
    "rotation": "D_x(h) = D_table(R_z(-angle) h); angle in radians, counter-clockwise about n",
    "ndf_normalisation": "integral of D(h) (h.n) dw = 1",
    "brdf": "a_d/pi + k_s F(i.h; eta)/F(1; eta) D(h) / (4 sigma(i) sigma(o))",
    "unobserved_bins": "tables hold a value in every bin; 'observed' says which were measured",
}

#: The bits of a fitted texel's ``fit_flags``: what its data could not determine, or where
#: the fit had to fall back to something safe (docs/material-folder.md).
FIT_FLAGS = {
    "no_fit": 1,             # too few usable samples: a safe default lobe, k_s = 0
    "ks_bounded": 2,         # k_s came out above 1 in some channel and was held at 1
    "albedo_bounded": 4,     # a_d came out outside [0, 1] and was held there
    "eta_at_bound": 8,       # η ran to an end of its search range: the data do not fix it
    "poor_fit": 16,          # the model misses the texel's own samples (residual above POOR_FIT)
    "nonfinite": 32,         # a value was NaN or Inf and was replaced
    "parametric": 64,        # its own lobe predicted its held-out samples better than its table
    "joint_lobe": 128,       # that lobe is its joint GGX fit, with the fit's own a_d, k_s and η
    "eta_pooled": 256,       # its own data did not determine η: it took its material's (pooled)
}

#: Relative residual (RMS of the model's error over RMS of the samples) above which a
#: texel is flagged ``poor_fit``: the model explains less than about 95 % of the samples'
#: energy there.
POOR_FIT = 0.25


def flag_names(flags) -> list[str]:
    """The names of the bits set in one texel's ``fit_flags`` value."""
    return [n for n, b in FIT_FLAGS.items() if int(flags) & b]


_MAPS = {  # file, channel, trailing shape
    "ndf_index": ("index.exr", "index", ()),
    "rotation": ("rotation.exr", "angle", ()),
    "ks": ("ks.exr", "RGB", (3,)),
    "eta": ("eta.exr", "eta", ()),
    "albedo": ("albedo.exr", "RGB", (3,)),
    "coverage": ("coverage.exr", "coverage", ()),
}


def observed_fraction(observed, chunk: int = 8192) -> np.ndarray:
    """Fraction of observed bins of each table, ``observed`` (K, n_theta, n_phi) bool
    (a memory map too: read ``chunk`` tables at a time)."""
    out = np.zeros(len(observed))
    for a in range(0, len(observed), chunk):
        part = read_rows(observed, a, a + chunk)
        out[a:a + len(part)] = part.reshape(len(part), -1).mean(1)
    return out


@dataclass
class Material:
    """A spatially varying tabulated microfacet material (docs/method.md §2; on disk,
    docs/material-folder.md).

    Parameters
    ----------
    grid : NDFGrid
        The layout of every NDF table.
    ndf : ndarray, (K, n_theta, n_phi)
        The K tables, normalised so that ∫ D (h·n) dω = 1.
    ndf_index : ndarray of int, (H, W)
        The table of each texel.
    rotation : float or ndarray, (H, W)
        Each texel's table turned about n, radians: D_x(h) = D_index(R_z(−angle) h).
    ks, albedo : ndarray, (H, W, 3)
        The specular reflectance k_s and the diffuse albedo a_d, in [0, 1].
    eta : float or ndarray, (H, W)
        The index of refraction of the normalised Fresnel term, ≥ 1.
    coverage : ndarray, (H, W), optional
        The fraction of each texel's bins that were observed (default: from ``observed``,
        else 1).
    observed, synthesized : ndarray of bool, (K, n_theta, n_phi), optional
        Per bin: measured, and filled by synthesis.
    confidence : ndarray, (H, W), optional
        Synthesis confidence in [0, 1].
    fit_residual : ndarray, (H, W), optional
        The fit's relative residual on each texel's own samples.
    fit_flags : ndarray of int, (H, W), optional
        What each texel's data could not determine (bits of :data:`FIT_FLAGS`).
    provenance : dict
        How the material was made (written to material.json).
    """

    grid: NDFGrid
    ndf: np.ndarray                 # (K, n_theta, n_phi), normalised tables
    ndf_index: np.ndarray           # (H, W) int
    rotation: np.ndarray            # (H, W) radians
    ks: np.ndarray                  # (H, W, 3)
    eta: np.ndarray                 # (H, W)
    albedo: np.ndarray              # (H, W, 3)
    coverage: np.ndarray | None = None      # (H, W) in [0, 1]
    observed: np.ndarray | None = None      # (K, n_theta, n_phi) bool
    synthesized: np.ndarray | None = None   # (K, n_theta, n_phi) bool
    confidence: np.ndarray | None = None    # (H, W) in [0, 1]
    fit_residual: np.ndarray | None = None  # (H, W) ≥ 0
    fit_flags: np.ndarray | None = None     # (H, W) bits of FIT_FLAGS
    provenance: dict = field(default_factory=dict)

    def __post_init__(self):
        self.ndf = np.asarray(self.ndf, dtype=np.float32).reshape(-1, *self.grid.shape)
        self.ndf_index = np.asarray(self.ndf_index).astype(np.int64)
        h, w = self.ndf_index.shape
        self.rotation = np.broadcast_to(np.asarray(self.rotation, np.float32), (h, w)).copy()
        self.ks = np.broadcast_to(np.asarray(self.ks, np.float32), (h, w, 3)).copy()
        self.eta = np.broadcast_to(np.asarray(self.eta, np.float32), (h, w)).copy()
        self.albedo = np.broadcast_to(np.asarray(self.albedo, np.float32), (h, w, 3)).copy()
        if self.coverage is None:
            in_range = self.ndf_index.size and 0 <= self.ndf_index.min() and \
                self.ndf_index.max() < len(self.ndf)
            self.coverage = (observed_fraction(self.observed)[self.ndf_index]
                             if self.observed is not None and in_range
                             else np.ones((h, w), np.float32))  # validate() reports bad indices
        self.coverage = np.asarray(self.coverage, np.float32)
        if self.fit_residual is not None:
            self.fit_residual = np.asarray(self.fit_residual, np.float32)
        if self.fit_flags is not None:
            self.fit_flags = np.asarray(self.fit_flags).astype(np.int64)

    @property
    def width(self) -> int:
        return self.ndf_index.shape[1]

    @property
    def height(self) -> int:
        return self.ndf_index.shape[0]

    @property
    def n_ndfs(self) -> int:
        return self.ndf.shape[0]

    def texel_ndfs(self, rows=None, cols=None) -> np.ndarray:
        """The NDF tables of texels, rotated into the texel frame: (..., n_theta, n_phi)."""
        rows = np.arange(self.height)[:, None] if rows is None else np.asarray(rows)
        cols = np.arange(self.width)[None, :] if cols is None else np.asarray(cols)
        rows, cols = np.broadcast_arrays(rows, cols)
        idx = self.ndf_index[rows, cols].ravel()
        out = self.grid.rotate(self.ndf[idx], self.rotation[rows, cols].ravel())
        return out.reshape(*rows.shape, *self.grid.shape)

    # -- validation -------------------------------------------------------------------
    def validate(self, where: Path | str = "material") -> None:
        """Raise :class:`FormatError` naming the file and the defect."""
        where = Path(where)
        h, w = self.ndf_index.shape
        k = self.n_ndfs

        def fail(name, problem):
            raise FormatError(where / name, problem)

        if k == 0:
            fail("ndf.exr", "holds no NDF table")
        if not np.all(np.isfinite(self.ndf)):
            fail("ndf.exr", "NDF table contains NaN or Inf")
        if np.any(self.ndf < 0):
            fail("ndf.exr", f"NDF table has negative values (min {self.ndf.min():g})")
        if np.any(self.ndf.reshape(k, -1).max(axis=1) <= 0):
            fail("ndf.exr", "an NDF table is zero everywhere")
        if self.ndf_index.min() < 0 or self.ndf_index.max() >= k:
            fail("index.exr", f"NDF index out of range [0, {k}): "
                              f"found {self.ndf_index.min()}..{self.ndf_index.max()}")
        for name, (fname, _, _) in _MAPS.items():
            a = getattr(self, name)
            if not np.all(np.isfinite(a)):
                fail(fname, "contains NaN or Inf")
        if np.any(self.ks < 0) or np.any(self.ks > 1):
            fail("ks.exr", f"k_s outside [0, 1] ({self.ks.min():g}..{self.ks.max():g})")
        if np.any(self.albedo < 0) or np.any(self.albedo > 1):
            fail("albedo.exr", f"albedo outside [0, 1] ({self.albedo.min():g}..{self.albedo.max():g})")
        if np.any(self.eta < 1):
            fail("eta.exr", f"index of refraction below 1 (min {self.eta.min():g})")
        for name in ("observed", "synthesized"):
            m = getattr(self, name)
            if m is not None and m.shape != self.ndf.shape:
                fail("ndf.exr", f"{name} mask has shape {m.shape}, expected {self.ndf.shape}")
        if self.confidence is not None and self.confidence.shape != (h, w):
            fail("confidence.exr", f"shape {self.confidence.shape}, expected {(h, w)}")
        for name in ("fit_residual", "fit_flags"):
            m = getattr(self, name)
            if m is not None and (m.shape != (h, w) or not np.all(np.isfinite(m)) or np.any(m < 0)):
                fail("quality.exr", f"{name} must be finite, ≥ 0 and of shape {(h, w)}")

    # -- the folder ---------------------------------------------------------------------
    def save(self, folder) -> Path:
        """Write the material folder atomically: a new folder is built beside the target
        and swapped in, so an existing material is never left half-written."""
        folder = Path(folder)
        self.validate(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        k, nt, nphi = self.ndf.shape
        ndf = {"D": self.ndf.reshape(k * nt, nphi)}
        for name in ("observed", "synthesized"):
            if getattr(self, name) is not None:
                ndf[name] = getattr(self, name).reshape(k * nt, nphi).astype(np.float32)
        write_exr(tmp / "ndf.exr", ndf)
        for name, (fname, channel, _) in _MAPS.items():
            write_exr(tmp / fname, {channel: getattr(self, name)})
        if self.confidence is not None:
            write_exr(tmp / "confidence.exr", {"confidence": self.confidence})
        if self.fit_residual is not None and self.fit_flags is not None:
            write_exr(tmp / "quality.exr", {"residual": self.fit_residual,
                                            "flags": np.asarray(self.fit_flags, np.uint32)})
        meta = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "grid": self.grid.to_json(),
            "texels": {"width": self.width, "height": self.height},
            "ndf_count": k,
            "conventions": CONVENTIONS,
            "provenance": self.provenance,
        }
        (tmp / "material.json").write_text(json.dumps(meta, indent=2) + "\n")
        return replace_folder(tmp, folder)

    @classmethod
    def load(cls, folder) -> "Material":
        """Read and validate a material folder; errors name the file and the defect."""
        folder = Path(folder)
        meta_path = folder / "material.json"
        if not folder.is_dir():
            raise FormatError(folder, "material folder does not exist")
        meta = read_format_json(meta_path, FORMAT_NAME, FORMAT_VERSION, "material file")
        try:
            grid = NDFGrid.from_json(meta.get("grid"))
        except ValueError as e:
            raise FormatError(meta_path, f"bad NDF grid: {e}") from e
        try:
            w, h = int(meta["texels"]["width"]), int(meta["texels"]["height"])
            k = int(meta["ndf_count"])
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(meta_path, f"bad or missing field ({e})") from e

        channels, _ = read_exr(folder / "ndf.exr")
        shape = (k * grid.n_theta, grid.n_phi)
        if "D" not in channels:
            raise FormatError(folder / "ndf.exr", "has no channel 'D'")
        if channels["D"].shape != shape:
            raise FormatError(folder / "ndf.exr",
                              f"NDF tables have shape {channels['D'].shape}, expected {shape} "
                              f"({k} tables of {grid.n_theta} x {grid.n_phi})")
        masks = {n: channels[n].reshape(k, *grid.shape) > 0.5
                 for n in ("observed", "synthesized") if n in channels}
        maps = {}
        for name, (fname, channel, trail) in _MAPS.items():
            maps[name] = read_channel(folder / fname, channel, (h, w) + trail)
        conf = None
        if (folder / "confidence.exr").exists():
            conf = read_channel(folder / "confidence.exr", "confidence", (h, w))
        quality = {}
        if (folder / "quality.exr").exists():
            quality = dict(zip(("fit_residual", "fit_flags"),
                               read_channels(folder / "quality.exr", ("residual", "flags"), (h, w))))
        mat = cls(grid=grid, ndf=channels["D"].reshape(k, *grid.shape), confidence=conf,
                  provenance=meta.get("provenance", {}), **maps, **masks, **quality)
        mat.validate(folder)
        return mat
