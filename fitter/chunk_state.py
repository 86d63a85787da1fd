"""What the per-texel fit of a chunk (:class:`fitter.partial.PartialNDFFit`) passes
between its steps: the inputs no iteration changes (:class:`ChunkInputs`), what a round
starts from (:class:`Start`) and what it leaves (:class:`Round`), and the per-texel
options each chunk is given its part of (:func:`per_texel_options`). Nothing else passes
from one round to the next."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .ggx_baseline import AnisotropicGGX
from .prior import LobeFit
from .sigma import SigmaLookup
from .splat import Splat


@dataclass(frozen=True)
class ChunkInputs:
    """What the fit of a chunk of texels reads and no iteration changes: the samples,
    their geometry and splatting stencils, the σ lookup, the observed region."""

    rho: np.ndarray         # (Q, N, 3)
    valid: np.ndarray       # (Q, N)
    cos_d: np.ndarray       # (Q, N)
    cos_i: np.ndarray       # (Q, N) n·i, the radiance weight of a sample
    slopes_t: np.ndarray    # (N, Q, 2) the half vectors' slopes, texel-major (fitter.prior.slopes)
    cos4_t: np.ndarray      # (N, Q) cos⁴θ_h, texel-major
    splat: Splat            # bilinear, into the NDF grid
    sigma: SigmaLookup
    region: np.ndarray      # (N, size) bool
    sampled: np.ndarray     # (N, size) bool
    splat_disk: Splat       # into the FILL_RASTER raster over the projected disk
    ok: np.ndarray          # (N,) texels with enough samples
    base: np.ndarray | None  # (N, size) completed tables (refit), normalised
    folds: np.ndarray       # (Q,) the cross-validation fold of each sample (fitter.validation)
    joint: AnisotropicGGX | None  # the joint fit (fitter.joint_lobe), several cameras
    joint_candidates: np.ndarray  # (N,) bool: texels for which the joint fit is a candidate


@dataclass(frozen=True)
class Start:
    """What a round starts from: the η and the per-texel choices it holds fixed, a_d/π,
    and the tables and lobes of the iteration before it."""

    eta: np.ndarray                 # (N,) held during the round
    counts: np.ndarray | None       # (N,) lobes per texel once chosen (lobes="auto"), else None
    ggx: np.ndarray                 # (N, 3) a_d/π of the GGX fit, NaN where not fitted
    hold: np.ndarray                # (N,) bool: a_d held at the GGX albedo (hold_broad)
    diffuse: np.ndarray             # (N, 3) a_d/π
    tables: np.ndarray | None       # (N, size) σ's tables; None: σ = 1 (docs/method.md §5.4)
    lobe: LobeFit | None            # warm start of the prior; None: cold start
    previous: np.ndarray | None     # (N, size) D of the iteration before; None in round 0
    sigma: tuple | None = None      # σ(i), σ(o) of ``tables`` where already made (followers)


@dataclass(frozen=True)
class Round:
    """What a round's last iteration leaves to the next round's start and η search, and
    the last round to the result."""

    start: Start           # what the round held (η, lobe counts, held albedo)
    tables: np.ndarray      # (N, size) D
    diffuse: np.ndarray     # (N, 3) a_d/π
    ks: np.ndarray          # (N, 3)
    lobe: LobeFit           # the prior
    sigma: tuple            # σ(i) (Q, N), σ(o) (1, N) or (Q, N) of the iteration
    p: np.ndarray           # (Q, N) P = k_s F̂ D at the samples
    e: np.ndarray           # (Q, N) E = P / F̂ = k_s D at the samples
    prior_s: np.ndarray     # (Q, N) the prior's E at the samples
    changes: np.ndarray     # mean relative change of the tables, per iteration


def per_texel_options(fit, n: int) -> dict:
    """``fit``'s per-texel options as (n, ...) arrays (None where not given; the joint
    texels only with a fixed η), checked, for :class:`fitter.partial.PartialNDFFit` to cut
    per chunk."""
    def texels(v, dtype, shape=()):
        return None if v is None else np.broadcast_to(np.asarray(v, dtype), (n, *shape))
    eta, held = texels(fit.eta, np.float64), texels(fit.held_albedo, np.float64, (3,))
    if held is not None and not np.all(((held >= 0.0) & (held <= 1.0)).all(1) | np.isnan(held).all(1)):
        raise ValueError("held_albedo must be in [0, 1] per texel, or NaN in all 3 channels where not held")
    return {"eta": eta, "joint_texels": None if eta is None else texels(fit.joint_texels, bool),
            "held_albedo": held}
