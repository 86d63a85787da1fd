"""Rotation-invariant matching of partial NDFs (docs/method.md §6): the distance, its FFT
evaluation over every cyclic rotation, and the sub-bin refinement.

Shape features. A partial table D_x is meaningful only on its known mask m_x and only up
to an unknown scale (k_s F̂ is found after synthesis, docs/method.md §5 step 6). We compare
the features g = (D / c)^½ (c = mean of D over the known bins): the square root keeps
the comparison scale-covariant while stopping a specular peak from outweighing its
shoulders and tails. Between a target x and an example y turned by r the distance is
the relative residual of the best scaled fit on the overlap O = m_x ∧ rot_r(m_y),

    d(x, y, r) = min_a Σ_O (g_x − a g_y,r)² / Σ_O g_x² = 1 − S_xy² / (S_xx S_yy),

in [0, 1], independent of both scales and normalised by the overlap; the overlap must
hold at least ``min_overlap`` bins. Every sum over O is a masked correlation along φ,

    N = ⟨m_x, m_y,r⟩,  S_xx = ⟨g_x², m_y,r⟩,  S_yy = ⟨m_x, g²_y,r⟩,  S_xy = ⟨g_x, g_y,r⟩,

so one FFT along φ per ring gives all n_φ cyclic shifts at once (docs/method.md §3): the sum
over rings of x̂_ring · conj(ŷ_ring) is, frequency by frequency, a matrix product over
rings. Rotation by a fraction f of a bin interpolates linearly between the shifts s and
s + 1 (exactly what NDFGrid.rotate does), so on the set where both are known the sums
are quadratic in f (:func:`refine_rotation`) and the angle is refined in closed form to
1/``substeps`` of a bin around the best shift: with 96 bins and 12 sub-steps the search
resolves 1152 angles, finer than the paper's M = 1000.
"""
from __future__ import annotations

import numpy as np
import scipy.fft

from .rotation_kernels import rotation_sums

#: Exponent of the shape features g = (D/c)^p (see the module docstring).
FEATURE_POWER = 0.5
#: Sub-bin rotation steps of the refinement: n_phi · SUBSTEPS angles in all.
SUBSTEPS = 12

_TINY = 1e-30


def shape_features(tables, known):
    """Features g (T, n_theta, n_phi) float32 and scales c (T,) float64 of partial tables.

    g = (max(D, 0) / c)^FEATURE_POWER on the known bins, 0 elsewhere; c = mean of D over
    the known bins (1 where there is no signal).
    """
    d = np.maximum(np.asarray(tables, dtype=np.float32), 0.0)
    m = np.asarray(known, dtype=bool)
    flat_d = d.reshape(len(d), -1)
    flat_m = m.reshape(len(m), -1)
    cnt = flat_m.sum(1)
    c = np.einsum("ij,ij->i", flat_d, flat_m, dtype=np.float64) / np.maximum(cnt, 1)
    c = np.where(c > 0, c, 1.0)
    g = np.power(d / c.astype(np.float32)[:, None, None], np.float32(FEATURE_POWER))
    g *= m
    return g.astype(np.float32, copy=False), c


def _rfft(a):
    return scipy.fft.rfft(np.asarray(a, dtype=np.float32), axis=-1)


class _Spectra:
    """φ-spectra of one side of the correlations: m, g², g, each (T, rings, n_freq), and
    the count of known bins per texel."""

    def __init__(self, g, known):
        m = known.astype(np.float32)
        self.count = known.reshape(len(known), -1).sum(1)
        self.parts = (_rfft(m), _rfft(g * g), _rfft(g))
        self._mm = None

    def take(self, idx):
        out = object.__new__(type(self))
        out.count = self.count[idx]
        out.parts = tuple(p[idx] for p in self.parts)
        out._mm = None
        return out


class TargetSpectra(_Spectra):
    """The target side: m_x, g_x², g_x."""

    def for_matmul(self):
        """(n_freq, T, rings) layouts for :func:`correlations_all`."""
        return tuple(np.ascontiguousarray(p.transpose(2, 0, 1)) for p in self.parts)


class ExampleSpectra(_Spectra):
    """The example side: m_y, g_y², g_y."""

    def for_matmul(self):
        """Conjugated (n_freq, rings, T) layouts, computed once per round."""
        if self._mm is None:
            self._mm = tuple(np.ascontiguousarray(np.conj(p).transpose(2, 1, 0))
                             for p in self.parts)
        return self._mm


def _pairs_of(t, e):
    """(target part, example part) of N, S_xx, S_yy, S_xy: parts are (m, g², g)."""
    (tm, tg2, tg), (em, eg2, eg) = t, e
    return ((tm, em), (tg2, em), (tm, eg2), (tg, eg))


def correlations_all(t: TargetSpectra, e: ExampleSpectra, n_phi: int):
    """The four correlations N, S_xx, S_yy, S_xy for every (target, example) pair and
    every cyclic shift: a tuple of arrays (n_phi, A, B) float32."""
    out = []
    for a, b in _pairs_of(t.for_matmul(), e.for_matmul()):
        c = np.matmul(a, b)     # per frequency: (A × rings) @ (rings × B), the ring sum
        out.append(scipy.fft.irfft(c, n=n_phi, axis=0).astype(np.float32, copy=False))
    return tuple(out)


def correlations_paired(t: TargetSpectra, e: ExampleSpectra, n_phi: int):
    """The four correlations for matched rows (target p with example p): (n_phi, P) each."""
    out = []
    for a, b in _pairs_of(t.parts, e.parts):
        c = np.einsum("prk,prk->pk", a, np.conj(b))
        out.append(scipy.fft.irfft(c, n=n_phi, axis=-1).T.astype(np.float32, copy=False))
    return tuple(out)


def _distance(n, sxx, syy, sxy, min_overlap, count_y, min_gain):
    """d = 1 − S_xy²/(S_xx S_yy) where the overlap and the gain (example bins that are new
    to the target) are large enough, +inf elsewhere (the feature scale is S_xy / S_yy)."""
    ok = (n >= min_overlap) & (count_y - n >= min_gain) & (sxx > 0) & (syy > 0) & (sxy > 0)
    cos2 = sxy * sxy / np.maximum(sxx * syy, _TINY)
    return np.where(ok, np.clip(1.0 - cos2, 0.0, 1.0), np.inf)


def integer_distances(stats, min_overlap, count_y, min_gain):
    """Distances (n_phi, ...) at every cyclic shift from the correlations ``stats``."""
    n, sxx, syy, sxy = stats
    return _distance(n, sxx, syy, sxy, min_overlap, count_y, min_gain)


class Turnable:
    """A set of tables (n, nt, nφ) prepared for turning rows by whole bins: a window of
    length nφ slid over the doubled φ axis and picked per row, so a turn is a copy of
    contiguous runs (much faster than a per-element gather) and the doubling is paid
    once per set, not per lookup."""

    def __init__(self, a):
        a = np.asarray(a)
        self.a, self.n_phi = a, a.shape[-1]
        self.doubled = np.concatenate([a, a], axis=-1)
        self.windows = np.lib.stride_tricks.sliding_window_view(self.doubled, self.n_phi, axis=-1)
        self.counts = a.reshape(len(a), -1).sum(1) if a.dtype == bool else None

    def turn(self, rows, shift):
        """Rows ``rows`` turned by integer ``shift`` bins: a[row, ..., j − shift]."""
        return self.windows[rows, :, (-np.asarray(shift)) % self.n_phi, :]


def _turn(a, shift, rows=None):
    if isinstance(a, Turnable):
        return a.turn(rows, shift)
    return Turnable(a).turn(np.arange(len(a)), shift)


def _whole_and_fraction(angle, n_phi):
    shift = np.asarray(angle, np.float64) / (2.0 * np.pi / n_phi)
    whole = np.floor(shift).astype(np.int64)
    return whole, shift - whole


def rotate_tables(tables, angle, rows=None):
    """NDFGrid.rotate of P tables by P angles, in float32 (the same arithmetic: the turn
    by whole bins, then linear interpolation towards the next bin). ``tables`` is an
    array (P, nt, nφ), or a :class:`Turnable` with the P ``rows`` to take from it."""
    n_phi = tables.n_phi if isinstance(tables, Turnable) else tables.shape[-1]
    whole, frac = _whole_and_fraction(angle, n_phi)
    frac = frac.astype(np.float32)[:, None, None]
    return ((1.0 - frac) * _turn(tables, whole, rows)
            + frac * _turn(tables, whole + 1, rows))


def rotate_masks(known, angle, rows=None):
    """Bins of the turned tables whose interpolation uses known bins only."""
    n_phi = known.n_phi if isinstance(known, Turnable) else known.shape[-1]
    whole, frac = _whole_and_fraction(angle, n_phi)
    return _turn(known, whole, rows) & (_turn(known, whole + 1, rows) | (frac <= 0)[:, None, None])


def refine_rotation(g_x, m_x, g_y, m_y, shift, min_overlap, min_gain,
                    substeps: int = SUBSTEPS, rows=None):
    """Sub-bin rotation search of P (target, example) pairs around integer ``shift``s.

    Rotating y by (s + f) bins is (1−f) y_s + f y_{s+1} (NDFGrid.rotate), defined on
    O = m_x ∧ m_y,s ∧ m_y,s+1; over that fixed set the sums are quadratic in f,

        S_yy(f) = (1−f)² ⟨y_s²⟩ + 2f(1−f) ⟨y_s y_{s+1}⟩ + f² ⟨y_{s+1}²⟩,
        S_xy(f) = (1−f) ⟨g_x y_s⟩ + f ⟨g_x y_{s+1}⟩,

    so each interval [s−1, s], [s, s+1] costs seven dot products and its 1/``substeps``
    sub-steps are closed-form. Returns (angle (P,) radians in [0, 2π), distance (P,),
    feature scale a (P,)). ``g_y``, ``m_y`` are arrays (P, nt, nφ) or :class:`Turnable`
    sets with the P ``rows`` to take from them.
    """
    n_phi = g_x.shape[-1]
    count_y = (m_y.counts[rows] if isinstance(m_y, Turnable)
               else m_y.reshape(len(m_y), -1).sum(1))
    base_y, base_m = (g_y.a if isinstance(g_y, Turnable) else g_y), (m_y.a if isinstance(m_y, Turnable) else m_y)
    rows = np.arange(len(shift)) if rows is None else np.asarray(rows)
    sums = rotation_sums(g_x, np.asarray(m_x, bool), base_y, np.asarray(base_m, bool), rows,
                         np.asarray(shift, np.int64))                      # (2, 7, P), one pass
    f = (np.arange(substeps, dtype=np.float64) / substeps)[:, None]        # (S, 1)
    best_d = np.full(len(shift), np.inf)
    best_a = np.zeros(len(shift))
    best_off = np.zeros(len(shift))
    cols = np.arange(len(shift))
    for base, (n, sxx, caa, cbb, cab, cxa, cxb) in zip((-1, 0), sums):
        syy = (1 - f) ** 2 * caa + 2 * f * (1 - f) * cab + f * f * cbb
        sxy = (1 - f) * cxa + f * cxb
        d = _distance(n, sxx, syy, sxy, min_overlap, count_y, min_gain)
        j = np.argmin(d, axis=0)
        dj = d[j, cols]
        better = dj < best_d
        best_d = np.where(better, dj, best_d)
        best_a = np.where(better, sxy[j, cols] / np.maximum(syy[j, cols], _TINY), best_a)
        best_off = np.where(better, base + f[j, 0], best_off)
    angle = np.mod((shift + best_off) * (2.0 * np.pi / n_phi), 2.0 * np.pi)
    return angle, best_d, best_a
