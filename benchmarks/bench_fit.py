"""Benchmark of the per-texel partial fit (docs/method.md §5): texels per second, samples
per second (texels × images) and peak memory at 128² and 800² texels (the paper's size).

Samples are generated directly from a known material (fitter.samples.reference_samples:
exact BRDF values at the texel centres, the geometry of microfacet.reference.test_manifest)
instead of writing and reading images, so that 800² texels need no 640,000-texel EXRs.
The 800² case is timed on a subset of chunks (``--max-chunks``) and extrapolated: every
chunk does the same work, independently of the others.

    .venv/bin/python benchmarks/bench_fit.py [--sizes 128 800] [--lights 20 20]
                                             [--malloc keep|default] [--compare-malloc]
                                             [--compare-jobs N [--jobs-size 64]]
                                             [--baseline-commit COMMIT [--rounds R]]

``--anchor-stride S`` is the fit's (``fit-material fit --anchor-stride``, by default its
default; :mod:`fitter.anchors`). The timed texels are spread over the sample, so a texel's
anchor is farther away than in a capture's contiguous chunks (at 64², every other texel:
one in eight is an anchor, against one in sixteen in a chunk of whole rows).

``--malloc keep`` (the default) runs with the heap setting ``fit-material`` uses
(:func:`fitter.heap.keep_freed_memory`); ``--compare-malloc`` runs both settings, each in
its own process, and prints their ratio.

``--compare-jobs N`` times ``fit-material fit`` itself (:func:`fitter.pipeline.fit_capture`,
partial fit only) on an ideal capture folder written for it (``--jobs-size``² texels,
``--lights``, closed form), with 1 and with N worker processes on the same chunks, and
prints the speed-up; the materials must be identical.

``--baseline-commit COMMIT`` times the same fit at an earlier commit: a temporary
``git worktree add --detach`` of it (removed afterwards), run with this virtual
environment's python and ``PYTHONPATH`` at the old tree, on the very samples this tree
generated (saved to a file; :func:`time_fit` uses only what both commits have:
``TexelSamples`` and ``PartialNDFFit(chunk, lobes).fit``). Both fits run in a fresh
process each, after a warm-up fit of 16 texels (compiled kernels loaded), and the table
gives both rows, the ratio of samples/s and the largest relative differences of the
two fits' tables, k_s, albedo and η. ``--rounds R`` runs both fits R times, interleaved
(this tree, COMMIT, this tree, …), and compares the best rate of each, printing every
round's ratio too: this machine's host takes a varying share of its CPU (a fit can run
at half speed for a while), and a slow spell then hits one fit of a round, not the
best of either.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from fitter.heap import keep_freed_memory
from fitter.partial import PartialNDFFit
from fitter.samples import reference_samples
from microfacet.procedural import tabulate_material
from microfacet.reference import test_manifest


def bench_samples(size, lights, chunk, max_chunks, ndf):
    """The benchmark's capture: reference samples of ``chunk × max_chunks`` texels (at
    most size²) spread over a size² concentric-GGX sample."""
    manifest = test_manifest(texels=(size, size), lights=lights, image_size=(64, 64))
    mat = tabulate_material(ndf, 0.15, 0.3, rotation_deg=0.0, eta=1.5, ks=0.2,
                            albedo=(0.4, 0.3, 0.2), texels=(size, size), pattern="concentric")
    n_total = size * size
    n = min(n_total, chunk * max_chunks)
    sel = np.linspace(0, n_total - 1, n).astype(np.int64)   # spread over the sample
    return reference_samples(manifest, mat, texels=sel)


def _partial_fit(chunk, lobes, anchor_stride):
    """``PartialNDFFit(chunk, lobes, anchor_stride)`` under either name of the lobes
    parameter (``n_lobes`` before the held-out choice of lobe), so that :func:`time_fit`
    runs at older commits; before the anchors (``anchor_stride``) every texel is fitted
    in full, as it was."""
    import inspect
    params = inspect.signature(PartialNDFFit).parameters
    kw = {"lobes" if "lobes" in params else "n_lobes": lobes}
    if "anchor_stride" in params:
        kw["anchor_stride"] = anchor_stride
    return PartialNDFFit(chunk=chunk, **kw)


def time_fit(samples, chunk, lobes, anchor_stride: int = 1, warm_up: bool = False):
    """The timed fit of ``samples``: texels/s, samples/s (texels × images), iterations,
    peak traced memory, and the fit. With ``warm_up``, a fit of 16 texels first (compiled
    kernels loaded, lookup caches filled), untimed."""
    if warm_up:
        _partial_fit(chunk, lobes, anchor_stride).fit(samples.subset(slice(0, min(16, samples.n_texels))))
    n, q = samples.n_texels, samples.n_lights
    tracemalloc.start()
    t0 = time.perf_counter()
    fit = _partial_fit(chunk, lobes, anchor_stride).fit(samples)
    t_fit = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return dict(timed=n, images=q, iters=int(fit.n_iter_), rate=n / t_fit, samples_rate=n * q / t_fit,
                fit_s=t_fit, peak_mib=peak / 2**20), fit


def run(size, lights, chunk, max_chunks, lobes, ndf, anchor_stride):
    t0 = time.perf_counter()
    samples = bench_samples(size, lights, chunk, max_chunks, ndf)
    t_samples = time.perf_counter() - t0
    r, _ = time_fit(samples, chunk, lobes, anchor_stride)
    return dict(r, size=size, texels=size * size, lights=int(np.prod(lights)),
                eta_total_s=size * size / r["rate"], samples_s=t_samples)


HEADER = (f"{'texels':>10} {'timed':>7} {'lights':>6} {'iters':>5} {'texels/s':>9} {'samples/s':>10} "
          f"{'full fit (s)':>12} {'peak MiB (fit)':>14} {'max RSS MiB':>11}")


def _row(r) -> str:
    """One line of :data:`HEADER`; samples/s counts texel × image (one light, one image)."""
    return (f"{r['size']:>5}x{r['size']:<4} {r['timed']:>7} {r['lights']:>6} {r['iters']:>5} "
            f"{r['rate']:>9.1f} {r['samples_rate']:>10.0f} {r['eta_total_s']:>12.0f} {r['peak_mib']:>14.0f} "
            f"{r['rss_mib']:>11.0f}")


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
    from fitter.pipeline import fit_capture
    from microfacet.reference import write_reference_capture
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


#: The fitted arrays that --baseline-commit compares between the two commits.
COMPARED = ("tables_", "ks_", "albedo_", "eta_")


def _save_samples(samples, path) -> None:
    np.savez(path, **{f.name: getattr(samples, f.name) for f in dataclasses.fields(samples)
                      if isinstance(getattr(samples, f.name), np.ndarray)})


def _load_samples(path):
    """TexelSamples of this tree's code from :func:`_save_samples`' file (the fields it has)."""
    from fitter.samples import TexelSamples
    with np.load(path) as z:
        return TexelSamples(**{f.name: z[f.name] for f in dataclasses.fields(TexelSamples) if f.name in z.files})


def fit_saved_samples(samples_path, out_path, chunk, lobes, anchor_stride) -> None:
    """The child process of --baseline-commit: :func:`time_fit` on saved samples, the
    fitted arrays to ``out_path``, one JSON line of timings to stdout."""
    r, fit = time_fit(_load_samples(samples_path), chunk, lobes, anchor_stride, warm_up=True)
    np.savez(out_path, **{k: np.asarray(getattr(fit, k)) for k in COMPARED})
    print(json.dumps(dict(r, rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)), flush=True)


def _fit_in(tree: Path, samples_path, out_path, chunk, lobes, anchor_stride, malloc) -> dict:
    """:func:`fit_saved_samples` in a fresh process that imports the packages of ``tree``."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--fit-saved", str(samples_path), str(out_path),
           "--chunk", str(chunk), "--lobes", str(lobes), "--anchor-stride", str(anchor_stride), "--malloc", malloc]
    p = subprocess.run(cmd, env=dict(os.environ, PYTHONPATH=str(tree)), cwd=tree, capture_output=True, text=True)
    if p.returncode:
        sys.exit(f"the fit in {tree} failed:\n{p.stderr}")
    return json.loads([line for line in p.stdout.splitlines() if line.startswith("{")][-1])


def _relative_differences(a, b):
    """Per texel, max |a − b| over its entries / max |b|; the largest and the median."""
    a, b = (np.asarray(x, np.float64).reshape(len(x), -1) for x in (a, b))
    d = np.abs(a - b).max(1) / np.maximum(np.abs(b).max(1), 1e-300)
    return float(d.max()), float(np.median(d))


def compare_commit(commit, sizes, lights, chunk, max_chunks, lobes, ndf, anchor_stride, malloc, rounds=1) -> None:
    """This tree's fit and that of ``commit`` (a temporary worktree), on the same samples;
    ``rounds`` times each, interleaved, the best rate of each compared."""
    root = Path(__file__).resolve().parents[1]
    sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", commit], check=True,
                         capture_output=True, text=True).stdout.strip()
    print(f"ground truth {ndf}, {lobes}-lobe prior, chunks of {chunk} texels, malloc {malloc}; "
          f"this tree against {sha}, each fit in its own process after a warm-up")
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", str(old), sha], check=True,
                       capture_output=True)
        try:
            print(f"{'code':>10} " + HEADER)
            for size in sizes:
                samples = bench_samples(size, lights, chunk, max_chunks, ndf)
                path = Path(tmp) / "samples.npz"
                _save_samples(samples, path)
                rows, ratios = {}, []
                for _ in range(rounds):           # interleaved, so that a slow spell of the host hits both
                    this_round = {}
                    for label, tree in (("this tree", root), (sha, old)):
                        r = _fit_in(tree, path, Path(tmp) / f"{label.replace(' ', '_')}.npz", chunk, lobes,
                                    anchor_stride, malloc)
                        this_round[label] = r = dict(r, size=size, lights=int(np.prod(lights)),
                                                     eta_total_s=size * size / r["rate"])   # rss_mib: the child's own
                        print(f"{label:>10} " + _row(r), flush=True)
                        if label not in rows or r["rate"] > rows[label]["rate"]:
                            rows[label] = r
                    ratios.append(this_round["this tree"]["samples_rate"] / this_round[sha]["samples_rate"])
                best = rows["this tree"]["samples_rate"] / rows[sha]["samples_rate"]
                print(f"{size}x{size}: samples/s this tree / {sha} = ×{best:.2f}"
                      + (f" (the best of {rounds} interleaved rounds each; round by round "
                         + ", ".join(f"×{x:.2f}" for x in ratios) + ")" if rounds > 1 else ""))
                with np.load(Path(tmp) / "this_tree.npz") as new, np.load(Path(tmp) / f"{sha}.npz") as ref:
                    diffs = ", ".join("{} {:.2g} (median {:.2g})".format(k.rstrip("_"), *_relative_differences(new[k], ref[k]))
                                      for k in COMPARED)
                print(f"  relative differences per texel, max: {diffs}")
        finally:
            subprocess.run(["git", "-C", str(root), "worktree", "remove", "--force", str(old)], check=False)
            subprocess.run(["git", "-C", str(root), "worktree", "prune"], check=False)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 800])
    ap.add_argument("--lights", type=int, nargs=2, default=[20, 20])
    ap.add_argument("--chunk", type=int, default=2048)
    ap.add_argument("--max-chunks", type=int, default=2)
    ap.add_argument("--lobes", type=lambda v: v if v == "auto" else int(v), default=1,
                    help="lobes of the shape prior: 1, 2, … or auto (fit-material fit's default)")
    ap.add_argument("--anchor-stride", type=int, default=None, metavar="S",
                    help="the fit's anchors (fit-material fit --anchor-stride; default its default, "
                         "1: every texel in full); a commit before them fits every texel in full")
    ap.add_argument("--ndf", default="ggx", help="ground-truth NDF (satin2 with --lobes 2)")
    ap.add_argument("--malloc", choices=["keep", "default"], default="keep",
                    help="heap setting: fit-material's (keep freed memory) or glibc's default")
    ap.add_argument("--compare-malloc", action="store_true", help="run both heap settings and print the ratio")
    ap.add_argument("--compare-jobs", type=int, default=None, metavar="N",
                    help="time fit-material fit with 1 and N worker processes")
    ap.add_argument("--jobs-size", type=int, default=64, help="texels per side for --compare-jobs")
    ap.add_argument("--baseline-commit", metavar="COMMIT",
                    help="also time the fit at COMMIT (a temporary worktree) on the same samples")
    ap.add_argument("--rounds", type=int, default=1, metavar="R",
                    help="with --baseline-commit: R interleaved rounds of both fits, the best of each compared")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--fit-saved", nargs=2, metavar=("SAMPLES", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.anchor_stride is None:    # this tree's default (a --fit-saved child is always given one)
        from fitter.anchors import ANCHOR_STRIDE
        a.anchor_stride = ANCHOR_STRIDE
    if a.malloc == "keep" and (a.fit_saved or a.baseline_commit):
        keep_freed_memory()
    if a.fit_saved:
        return fit_saved_samples(*a.fit_saved, a.chunk, a.lobes, a.anchor_stride)
    if a.baseline_commit:
        return compare_commit(a.baseline_commit, a.sizes, tuple(a.lights), a.chunk, a.max_chunks, a.lobes,
                              a.ndf, a.anchor_stride, a.malloc, a.rounds)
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
        r = run(size, tuple(a.lights), a.chunk, a.max_chunks, a.lobes, a.ndf, a.anchor_stride)
        r["rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(r) if a.json else _row(r), flush=True)


if __name__ == "__main__":
    main()
