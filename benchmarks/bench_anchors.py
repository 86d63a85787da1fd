"""Anchor texels (fitter.anchors, docs/fitting.md "Anchor texels") on spatial variation
finer than their grid: the partial fit in full and anchored, on a mosaic of three
materials in random squares of P texels under a per-texel albedo texture, their seconds
and their errors against the truth.

    .venv/bin/python benchmarks/bench_anchors.py [--size 32] [--patches 3 6 8] [--anchor-stride 4]
                                                 [--without-guard]

The materials: a broad GGX (α 0.6, η 1.3, k_s 0.05), an anisotropic GGX (0.1 × 0.3,
η 1.8, k_s 0.3) and a Beckmann (0.2 × 0.08, η 2.5, k_s 0.15), each square at its own
angle; exact samples (fitter.samples.reference_samples) under 20 × 20 lights; the auto
prior, one chunk. Errors per texel: |a_d − truth| (mean over RGB), |k_s − truth| (mean
over RGB), |log η / η_true|.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from fitter import anchors
from fitter.heap import keep_freed_memory
from fitter.partial import PartialNDFFit
from fitter.samples import reference_samples
from microfacet.analytic import make_ndf
from microfacet.grid import DEFAULT_GRID
from microfacet.material import Material
from microfacet.reference import test_manifest

GUARD = anchors.FOLLOW_MISFIT
#: (NDF, α_u, α_v, η, k_s) of the mosaic's materials.
MATERIALS = (("ggx", 0.6, 0.6, 1.3, 0.05), ("ggx", 0.1, 0.3, 1.8, 0.3), ("beckmann", 0.2, 0.08, 2.5, 0.15))


def mosaic(size: int, patch: int, seed: int = 1) -> Material:
    """The mosaic: MATERIALS in random squares of ``patch`` texels, ``size``² texels."""
    rng = np.random.default_rng(seed)
    tables = np.stack([DEFAULT_GRID.tabulate(make_ndf(k, a, b)) for k, a, b, _, _ in MATERIALS])
    cells = -(-size // patch)
    def squares(a):
        return np.kron(a, np.ones((patch, patch), a.dtype))[:size, :size]
    kind = squares(rng.integers(0, len(MATERIALS), (cells, cells)))
    ks = np.array([m[4] for m in MATERIALS])[kind][..., None] * np.array([1.0, 0.9, 0.8])
    return Material(grid=DEFAULT_GRID, ndf=tables, ndf_index=kind, rotation=squares(rng.uniform(0, np.pi, (cells, cells))),
                    ks=ks.astype(np.float32), eta=np.array([m[3] for m in MATERIALS])[kind],
                    albedo=rng.uniform(0.1, 0.7, (size, size, 3)).astype(np.float32),
                    provenance={"source": "benchmarks/bench_anchors.py", "patch": patch})


def errors(fit, mat):
    n = mat.ndf_index.size
    return (np.abs(fit.albedo_ - mat.albedo.reshape(n, 3)).mean(1), np.abs(fit.ks_ - mat.ks.reshape(n, 3)).mean(1),
            np.abs(np.log(fit.eta_ / mat.eta.ravel())))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--patches", type=int, nargs="+", default=[3, 6, 8])
    ap.add_argument("--anchor-stride", type=int, default=4)
    ap.add_argument("--without-guard", action="store_true",
                    help="also the anchored fit with every follower keeping its anchor's state "
                         "(fitter.anchors.FOLLOW_MISFIT infinite), to show what the guard is for")
    a = ap.parse_args()
    keep_freed_memory()
    fits = [("full", 1), ("anchored", a.anchor_stride)] + ([("unguarded", a.anchor_stride)] if a.without_guard else [])
    manifest = test_manifest(texels=(a.size, a.size), lights=(20, 20), image_size=(64, 64))
    print(f"{a.size}² texels, auto prior, anchors every {a.anchor_stride}; errors: mean (a_d, k_s), median (η)")
    print(f"{'P':>3} {'fit':>9} {'s':>6} {'followed':>9} {'a_d err':>8} {'k_s err':>8} {'η |log|':>8}")
    for patch in a.patches:
        mat = mosaic(a.size, patch)
        samples = reference_samples(manifest, mat)
        PartialNDFFit(lobes="auto").fit(samples.subset(slice(0, 16)))         # kernels loaded
        for label, stride in fits:
            anchors.FOLLOW_MISFIT = np.inf if label == "unguarded" else GUARD
            t0 = time.perf_counter()
            fit = PartialNDFFit(chunk=samples.n_texels, lobes="auto", anchor_stride=stride).fit(samples)
            dt = time.perf_counter() - t0
            ea, ek, ee = errors(fit, mat)
            print(f"{patch:>3} {label:>9} {dt:>6.1f} {int(fit.followed_.sum()):>9} {ea.mean():>8.4f} "
                  f"{ek.mean():>8.4f} {np.median(ee):>8.3f}", flush=True)


if __name__ == "__main__":
    main()
