"""Benchmark of the per-texel partial fit (docs/method.md §5): texels per second, samples
per second (texel × image: one sample per texel and light) and peak memory at 128² and
800² texels (the paper's size).

Samples are generated directly from a known material (fitter.samples.reference_samples:
exact BRDF values at the texel centres, the geometry of microfacet.reference.test_manifest)
instead of writing and reading images, so that 800² texels need no 640,000-texel EXRs.
The 800² case is timed on a subset of chunks (``--max-chunks``) and extrapolated: every
chunk does the same work, independently of the others.

    .venv/bin/python benchmarks/bench_fit.py [--sizes 128 800] [--lights 20 20]
                                             [--malloc keep|default] [--compare-malloc]
                                             [--compare-jobs N [--jobs-size 64]]

``--malloc keep`` (the default) runs with the heap setting ``fit-material`` uses
(:func:`fitter.heap.keep_freed_memory`); ``--compare-malloc`` runs both settings, each in
its own process, and prints their ratio.

``--compare-jobs N`` times ``fit-material fit`` itself (:func:`fitter.pipeline.fit_capture`,
partial fit only) on an ideal capture folder written for it (``--jobs-size``² texels,
``--lights``, closed form), with 1 and with N worker processes on the same chunks, and
prints the speed-up; the materials must be identical.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from fitter.pipeline import fit_capture
from fitter.heap import keep_freed_memory
from fitter.partial import PartialNDFFit
from fitter.samples import reference_samples
from microfacet.procedural import tabulate_material
from microfacet.reference import test_manifest, write_reference_capture


def run(size, lights, chunk, max_chunks, lobes, ndf):
    manifest = test_manifest(texels=(size, size), lights=lights, image_size=(64, 64))
    mat = tabulate_material(ndf, 0.15, 0.3, rotation_deg=0.0, eta=1.5, ks=0.2,
                            albedo=(0.4, 0.3, 0.2), texels=(size, size), pattern="concentric")
    n_total = size * size
    n = min(n_total, chunk * max_chunks)
    sel = np.linspace(0, n_total - 1, n).astype(np.int64)   # spread over the sample
    t0 = time.perf_counter()
    samples = reference_samples(manifest, mat, texels=sel)
    t_samples = time.perf_counter() - t0
    tracemalloc.start()
    t0 = time.perf_counter()
    fit = PartialNDFFit(chunk=chunk, lobes=lobes).fit(samples)
    t_fit = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rate = n / t_fit
    return dict(size=size, texels=n_total, timed=n, lights=int(np.prod(lights)),
                iters=fit.n_iter_, rate=rate, eta_total_s=n_total / rate,
                peak_mib=peak / 2**20, samples_s=t_samples)


HEADER = (f"{'texels':>10} {'timed':>7} {'lights':>6} {'iters':>5} {'texels/s':>9} {'samples/s':>10} "
          f"{'full fit (s)':>12} {'peak MiB (fit)':>14} {'max RSS MiB':>11}")


def _row(r) -> str:
    """One line of :data:`HEADER`; samples/s counts texel × image (one light, one image)."""
    return (f"{r['size']:>5}x{r['size']:<4} {r['timed']:>7} {r['lights']:>6} {r['iters']:>5} "
            f"{r['rate']:>9.1f} {r['rate'] * r['lights']:>10.3g} {r['eta_total_s']:>12.0f} "
            f"{r['peak_mib']:>14.0f} {r['rss_mib']:>11.0f}")


def compare_malloc(argv) -> None:
    """Both heap settings, each in a fresh process (mallopt cannot be undone), and the
    ratio of texels/s and of max RSS, keep / default."""
    results = {}
    for mode in ("default", "keep"):
        out = subprocess.run([sys.executable, __file__, *argv, "--malloc", mode, "--json"],
                             check=True, capture_output=True, text=True).stdout
        results[mode] = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    print(f"{'malloc':>8} " + HEADER)
    for mode, rows in results.items():
        for r in rows:
            print(f"{mode:>8} " + _row(r))
    for d, k in zip(results["default"], results["keep"]):
        print(f"{d['size']}x{d['size']}: keep / default: texels/s ×{k['rate'] / d['rate']:.2f}, "
              f"max RSS ×{k['rss_mib'] / d['rss_mib']:.2f}")


def compare_jobs(size, lights, chunk, jobs, lobes, ndf) -> None:
    """``fit_capture`` with 1 and with ``jobs`` worker processes on one capture folder."""
    keep_freed_memory()
    mat = tabulate_material(ndf, 0.15, 0.3, rotation_deg=0.0, eta=1.5, ks=0.2,
                            albedo=(0.4, 0.3, 0.2), texels=(size, size), pattern="concentric")
    n = size * size
    print(f"fit-material fit, partial fit only: {size}x{size} texels, {lights[0] * lights[1]} lights, "
          f"{-(-n // chunk)} chunks of {chunk} texels, ground truth {ndf}, {lobes}-lobe prior")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        capture = write_reference_capture(Path(tmp) / "capture", test_manifest(texels=(size, size),
                                          lights=lights), mat)
        print(f"(capture written in {time.perf_counter() - t0:.0f} s)")
        print(f"{'jobs':>5} {'wall s':>8} {'texels/s':>9} {'samples/s':>10} {'speed-up':>8}")
        walls, mats = {}, {}
        for j in (1, jobs):
            t0 = time.perf_counter()
            mats[j] = fit_capture(capture, Path(tmp) / f"m{j}", chunk=chunk, lobes=lobes, jobs=j,
                                  synthesis=False, progress=False).material
            walls[j] = time.perf_counter() - t0
            print(f"{j:>5} {walls[j]:>8.1f} {n / walls[j]:>9.1f} {n * lights[0] * lights[1] / walls[j]:>10.3g} "
                  f"{walls[1] / walls[j]:>8.2f}", flush=True)
    same = all(np.array_equal(getattr(mats[1], k), getattr(mats[jobs], k)) for k in ("ndf", "ks", "eta", "albedo"))
    print(f"identical materials: {'yes' if same else 'NO'}; max RSS of one worker "
          f"{resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.0f} MiB, of this process "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 800])
    ap.add_argument("--lights", type=int, nargs=2, default=[20, 20])
    ap.add_argument("--chunk", type=int, default=2048)
    ap.add_argument("--max-chunks", type=int, default=2)
    ap.add_argument("--lobes", type=int, default=1)
    ap.add_argument("--ndf", default="ggx", help="ground-truth NDF (satin2 with --lobes 2)")
    ap.add_argument("--malloc", choices=["keep", "default"], default="keep",
                    help="heap setting: fit-material's (keep freed memory) or glibc's default")
    ap.add_argument("--compare-malloc", action="store_true", help="run both heap settings and print the ratio")
    ap.add_argument("--compare-jobs", type=int, default=None, metavar="N",
                    help="time fit-material fit with 1 and N worker processes")
    ap.add_argument("--jobs-size", type=int, default=64, help="texels per side for --compare-jobs")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.compare_jobs:
        return compare_jobs(a.jobs_size, tuple(a.lights), a.chunk, a.compare_jobs, a.lobes, a.ndf)
    if a.compare_malloc:
        keep = [x for x in sys.argv[1:] if x != "--compare-malloc"]
        return compare_malloc(keep)
    if a.malloc == "keep":
        keep_freed_memory()
    if not a.json:
        print(f"ground truth {a.ndf}, {a.lobes}-lobe prior, chunks of {a.chunk} texels, malloc {a.malloc}")
        print(HEADER)
    for size in a.sizes:
        r = run(size, tuple(a.lights), a.chunk, a.max_chunks, a.lobes, a.ndf)
        r["rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(r) if a.json else _row(r), flush=True)


if __name__ == "__main__":
    main()
