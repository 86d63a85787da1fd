"""Benchmark of example-based microfacet synthesis (docs/method.md §6, issue 5).

For each size N = W × W texels: a concentric brushed-metal ground truth is observed with
the reference single-view geometry (4 cm sample), written to .npy memory maps on disk
(T × 3072 float32, as the fitter hands it over), and completed by the accelerated
search with outputs memory-mapped in a work folder. Each size runs in its own process,
so its peak resident memory (ru_maxrss; it includes the pages of the memory maps that
were resident; the passes over them release the pages of each chunk once done,
microfacet.streaming) is its own; "anon/mapped" splits it into the peaks of anonymous
and of file-backed memory (/proc/self/status, sampled). Prints a table with the rate in texels per second
(synthesis works on NDF tables, after the images: a texel is its unit, there is no
texel × image sample to count) and the growth exponents of the wall time and of the peak
memory between successive sizes (log t₂/t₁ / log N₂/N₁; N log N doubling N gives
≈ 1.0–1.1).

    .venv/bin/python benchmarks/bench_synthesis.py 128 256 512 800 [--workdir DIR]
                                                   [--dictionary K] [--jobs N]

``--jobs N`` (N > 1) runs the per-texel stage on a local Dask cluster of N single-threaded
workers (:mod:`fitter.synthesis_texels`, as ``fit -j N`` does); the peak memory is then
this process's, the workers' not counted.

``--dictionary K`` also compresses each completed result into K canonical NDFs
(:func:`fitter.dictionary.to_dictionary`, what ``fit-material fit --dictionary K`` writes)
and prints its time, its relative error against the completed tables and the size of
the tables, dense against compressed.
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "helpers"))   # the synthetic partial captures of the tests


class PeakMemory:
    """The largest anonymous and file-backed (memory-mapped) resident memory of this
    process, GB, sampled every 50 ms from /proc/self/status (None where there is none)."""

    def __init__(self):
        self.anon = self.mapped = None
        if Path("/proc/self/status").exists():
            self.anon = self.mapped = 0.0
            threading.Thread(target=self._watch, daemon=True).start()

    def _watch(self):
        while True:
            kb = {}
            for line in open("/proc/self/status"):
                if line.startswith(("RssAnon", "RssFile", "RssShmem")):
                    k, v = line.split(":")
                    kb[k] = int(v.split()[0])
            self.anon = max(self.anon, kb["RssAnon"] / 2**20)
            self.mapped = max(self.mapped, (kb["RssFile"] + kb["RssShmem"]) / 2**20)
            time.sleep(0.05)


def _rows(a, idx, step: int = 256):
    """``a[idx]`` gathered ``step`` rows at a time, the memory map's pages let go after
    each (a fancy index maps the pages around every row it touches)."""
    import numpy as np

    from microfacet.streaming import release

    parts = []
    for i in range(0, len(idx), step):
        parts.append(np.asarray(a[idx[i:i + step]]))
        release(a)
    return np.concatenate(parts)


def run_one(width: int, folder: Path, atoms: int = 0, jobs: int = 1) -> dict:
    import numpy as np

    from synthesis_testdata import default_manifest, partial_capture, relative_l2

    from fitter.dictionary import dictionary_error, to_dictionary
    from fitter.synthesis import synthesize
    from microfacet.grid import DEFAULT_GRID as G
    from microfacet.procedural import tabulate_material

    n = width * width
    peak = PeakMemory()
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    mat = tabulate_material(ndf="ggx", alpha_u=0.08, alpha_v=0.35, pattern="concentric",
                            texels=(width, width), grid=G)
    out = {"truth": None,
           "tables": np.lib.format.open_memmap(folder / "tables.npy", "w+", np.float32, (n,) + G.shape),
           "observed": np.lib.format.open_memmap(folder / "observed.npy", "w+", bool, (n,) + G.shape)}
    partial_capture(mat, default_manifest((width, width), 0.04), noise=0.01,
                    scale_range=(0.5, 2.0), seed=1, out=out)
    for a in out.values():
        if a is not None:
            a.flush()
    t_gen = time.perf_counter() - t0
    del out
    tables = np.load(folder / "tables.npy", mmap_mode="r")
    observed = np.load(folder / "observed.npy", mmap_mode="r")
    t1 = time.perf_counter()
    from fitter.engine import ChunkEngine
    with ChunkEngine(jobs, progress=False) as engine:
        res = synthesize(G, tables, observed, progress=False, workdir=folder / "work", engine=engine)
    wall = time.perf_counter() - t1
    # error on a sample of texels (the truth is regenerated for those only)
    idx = np.sort(np.random.default_rng(0).choice(n, min(n, 4096), replace=False))
    rows, cols = np.divmod(idx, width)
    scale = np.random.default_rng(1).uniform(0.5, 2.0, size=n).astype(np.float32)[idx]
    truth = mat.texel_ndfs(rows, cols).astype(np.float32) * scale[:, None, None]
    err = relative_l2(_rows(res.tables, idx), truth, ~_rows(observed, idx))
    s = res.stats
    extra = {}
    if atoms:
        t2 = time.perf_counter()
        canonical, index, rotation = to_dictionary(G, res.tables, n_atoms=atoms)
        extra = {"atoms": len(canonical), "dictionary_s": time.perf_counter() - t2,
                 "dictionary_error": dictionary_error(G, res.tables, canonical, index, rotation),
                 "dense_mb": n * G.size * 4 / 2**20, "dictionary_mb": canonical.nbytes / 2**20}
    return {**extra, "width": width, "texels": n, "wall_s": wall, "generate_s": t_gen,
            "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
            "peak_anon_gb": peak.anon, "peak_mapped_gb": peak.mapped,
            "error_unobserved": err, "clusters": s.get("clusters"),
            "distance_evaluations": s["distance_evaluations"],
            "brute_equivalent": n * (n - 1) * max(s.get("rounds", 1), 1),
            "complete": s["complete_fraction"], "confidence": s["confidence_mean"],
            "t_cluster": s.get("time_cluster_s"), "t_reps": s.get("time_representatives_s"),
            "t_texels": s.get("time_texels_s")}


def _exponent(prev, row, key) -> str:
    """log(row/prev) of ``key`` over log(row/prev) of the texel count ('' for the first)."""
    if prev is None:
        return ""
    return f"{math.log(row[key] / prev[key]) / math.log(row['texels'] / prev['texels']):.2f}"


def _split(row) -> str:
    """Peak anonymous / memory-mapped GB ('' where not measured)."""
    if row.get("peak_anon_gb") is None:
        return ""
    return f"{row['peak_anon_gb']:.2f}/{row['peak_mapped_gb']:.2f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("widths", nargs="*", type=int, default=[128, 256])
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--dictionary", type=int, default=0, metavar="K",
                    help="also time the compression into K canonical NDFs")
    ap.add_argument("--jobs", type=int, default=1, metavar="N",
                    help="the per-texel stage on a local Dask cluster of N workers")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    base = Path(args.workdir or tempfile.mkdtemp(prefix="bench_synthesis_"))
    if args.child is not None:
        print(json.dumps(run_one(args.child, base / f"w{args.child}", args.dictionary, args.jobs)))
        return
    rows = []
    try:
        for w in args.widths:
            p = subprocess.run([sys.executable, __file__, "--child", str(w), "--workdir", str(base),
                                "--dictionary", str(args.dictionary), "--jobs", str(args.jobs)],
                               capture_output=True, text=True)
            if p.returncode != 0:
                print(p.stderr[-3000:], file=sys.stderr)
                break
            rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
            shutil.rmtree(base / f"w{w}", ignore_errors=True)
            r = rows[-1]
            print(f"{r['width']}² done: {r['wall_s']:.1f} s", file=sys.stderr, flush=True)
    finally:
        if args.workdir is None:
            shutil.rmtree(base, ignore_errors=True)
    print(f"{'texels':>10} {'wall s':>8} {'texels/s':>8} {'peak GB':>8} {'anon/mapped':>11} {'exp. t':>6} "
          f"{'exp. GB':>7} {'clusters':>8} {'dist.evals':>11} {'brute/acc':>10} {'err unobs':>9} {'complete':>8} "
          f"{'t clus/reps/texels s':>22}")
    for i, r in enumerate(rows):
        q = rows[i - 1] if i else None
        print(f"{r['width']:>5}²{r['texels']:>5} {r['wall_s']:>8.1f} {r['texels'] / r['wall_s']:>8.0f} "
              f"{r['peak_rss_gb']:>8.2f} {_split(r):>11} {_exponent(q, r, 'wall_s'):>6} "
              f"{_exponent(q, r, 'peak_rss_gb'):>7} "
              f"{r['clusters']:>8} {r['distance_evaluations']:>11.3g} "
              f"{r['brute_equivalent'] / r['distance_evaluations']:>10.3g} "
              f"{r['error_unobserved']:>9.3f} {r['complete']:>8.2f} "
              f"{r['t_cluster']:>7.1f}/{r['t_reps']:.1f}/{r['t_texels']:.1f}")

    if args.dictionary:
        print(f"\n{'texels':>10} {'atoms':>6} {'dict s':>7} {'texels/s':>8} {'rel. error':>10} "
              f"{'dense MB':>9} {'dict MB':>8}")
        for r in rows:
            print(f"{r['width']:>5}²{r['texels']:>5} {r['atoms']:>6} {r['dictionary_s']:>7.1f} "
                  f"{r['texels'] / r['dictionary_s']:>8.0f} {r['dictionary_error']:>10.3f} "
                  f"{r['dense_mb']:>9.0f} {r['dictionary_mb']:>8.1f}")


if __name__ == "__main__":
    main()
