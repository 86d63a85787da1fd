"""Ground-truth materials from analytic NDFs with a per-texel rotation field."""
from __future__ import annotations

import numpy as np

from .analytic import make_ndf
from .grid import DEFAULT_GRID, NDFGrid
from .material import Material

#: Rotation fields accepted by :func:`rotation_field` (and ``fit-material tabulate``).
PATTERNS = ("uniform", "concentric", "checker")


def rotation_field(pattern: str, width: int, height: int, base_deg: float = 0.0,
                   squares: int = 4) -> np.ndarray:
    """Per-texel rotation (radians) of the NDF about the normal.

    uniform: ``base_deg`` everywhere. concentric: brushed along circles about the sample
    centre (the tangent direction, plus ``base_deg``). checker: a warp/weft checker of
    ``squares`` × ``squares`` squares, alternate squares turned by 90°.
    """
    base = np.radians(base_deg)
    rows, cols = np.mgrid[0:height, 0:width]
    if pattern == "uniform":
        return np.full((height, width), base)
    if pattern == "concentric":
        x = (cols + 0.5) / width - 0.5
        y = (rows + 0.5) / height - 0.5
        return np.mod(np.arctan2(y, x) + 0.5 * np.pi + base, 2 * np.pi)
    if pattern == "checker":
        odd = ((rows * squares // height) + (cols * squares // width)) % 2
        return base + 0.5 * np.pi * odd
    raise ValueError(f"unknown pattern {pattern!r}; choose from {', '.join(PATTERNS)}")


def tabulate_material(ndf: str = "ggx", alpha_u: float = 0.2, alpha_v: float | None = None,
                      rotation_deg: float = 0.0, eta: float = 1.5, ks=0.04,
                      albedo=(0.0, 0.0, 0.0), texels=(1, 1), pattern: str = "uniform",
                      grid: NDFGrid = DEFAULT_GRID, squares: int = 4) -> Material:
    """A material with one analytic NDF, rotated per texel by ``pattern``."""
    width, height = texels
    table = grid.tabulate(make_ndf(ndf, alpha_u, alpha_v))
    rot = rotation_field(pattern, width, height, rotation_deg, squares)
    return Material(
        grid=grid, ndf=table[None], ndf_index=np.zeros((height, width), np.int64),
        rotation=rot, ks=np.broadcast_to(np.asarray(ks, np.float32), (3,)), eta=eta,
        albedo=np.asarray(albedo, np.float32),
        provenance={"source": "tabulated", "ndf": ndf, "alpha_u": alpha_u,
                    "alpha_v": alpha_u if alpha_v is None else alpha_v,
                    "rotation_deg": rotation_deg, "pattern": pattern})
