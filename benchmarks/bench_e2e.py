"""End to end at the paper's scale: ``fit-material fit`` of an 800 × 800-texel capture
(issue 16's must-show 2): the wall time of the whole fit (sample cache, partial fit,
synthesis, refit, dictionary output) and the peak memory of all its processes together.

The capture is closed-form (microfacet.reference.write_reference_capture: exact BRDF
values of a concentric anisotropic GGX, no noise), written once into ``--workdir`` and
reused by later runs; ``--pixels-per-texel`` sets the image size (1.25: about
1000 × 720 px at 800², 8.6 MB per EXR).

    .venv/bin/python benchmarks/bench_e2e.py [--size 800] [--lights 20 20] [--jobs 2] [--lobes auto] [--anchor-stride 4]
                                             [--workdir /tmp/bench_e2e] [--pixels-per-texel 1.25] [--keep-work]

``--lobes`` is the fit's prior (``fit --lobes``; "auto", the CLI's default, or 1 or 2);
``--anchor-stride`` its anchors (``fit --anchor-stride``, by default the CLI's);
``--keep-work`` keeps the work folder (``WORKDIR/work``: the checkpoints of every stage,
synthesis's tables) for profiling a stage's chunk afterwards.

Memory is sampled every second as the summed resident set of this process and all its
descendants (the Dask workers), so a peak between two samples can be missed.
"""
from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import psutil

from fitter.anchors import ANCHOR_STRIDE
from fitter.heap import keep_freed_memory
from fitter.pipeline import fit_capture
from microfacet.procedural import tabulate_material
from microfacet.reference import test_manifest, write_reference_capture


def write_capture(folder: Path, size: int, lights, pixels_per_texel: float) -> float:
    """The closed-form capture (skipped if ``folder`` holds one); seconds taken."""
    if (folder / "manifest.json").is_file():
        return 0.0
    t = time.perf_counter()
    m = test_manifest(texels=(size, size), lights=lights, pixels_per_texel=pixels_per_texel)
    mat = tabulate_material("ggx", 0.15, 0.3, rotation_deg=0.0, eta=1.5, ks=0.2, albedo=(0.4, 0.3, 0.2),
                            texels=(size, size), pattern="concentric")
    write_reference_capture(folder, m, mat)
    return time.perf_counter() - t


class PeakMemory:
    """The largest summed RSS of this process and its descendants, sampled every second,
    each process's share at that moment (``parts``: this process first, then the others
    largest first) and when it was (``when``, seconds from the start)."""

    def __init__(self):
        self.peak, self.parts, self.when, self._stop = 0, [], 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        me, start = psutil.Process(), time.perf_counter()
        while not self._stop.wait(1.0):
            rss = []
            for p in [me] + me.children(recursive=True):
                try:
                    rss.append(p.memory_info().rss)
                except psutil.Error:
                    pass
            if sum(rss) > self.peak:
                self.peak, self.parts = sum(rss), rss[:1] + sorted(rss[1:], reverse=True)
                self.when = time.perf_counter() - start

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=800)
    ap.add_argument("--lights", type=int, nargs=2, default=(20, 20))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--workdir", default="/tmp/bench_e2e")
    ap.add_argument("--pixels-per-texel", type=float, default=1.25)
    ap.add_argument("--lobes", default="auto", type=lambda v: v if v == "auto" else int(v))
    ap.add_argument("--anchor-stride", type=int, default=ANCHOR_STRIDE,
                    help="fit --anchor-stride (its default; 1: every texel in full)")
    ap.add_argument("--keep-work", action="store_true", help="keep WORKDIR/work after the fit")
    args = ap.parse_args()
    keep_freed_memory()           # as fit-material does (fitter.heap); its workers follow
    root = Path(args.workdir)
    capture = root / f"capture_{args.size}"
    wrote = write_capture(capture, args.size, tuple(args.lights), args.pixels_per_texel)
    print(f"capture: {args.size}² texels, {args.lights[0] * args.lights[1]} images"
          + (f", written in {wrote:.0f} s" if wrote else ", reused"), flush=True)
    t = time.perf_counter()
    with PeakMemory() as mem:
        r = fit_capture(capture, root / "material", work=root / "work", jobs=args.jobs, lobes=args.lobes,
                        anchor_stride=args.anchor_stride, progress=True, restart=True,
                        keep_work=args.keep_work)
    wall = time.perf_counter() - t
    n = args.size * args.size
    print(f"| texels | images | jobs | wall min | texels/s | samples/s | peak GB (all processes) | stages |")
    print(f"|---|---|---|---|---|---|---|---|")
    print(f"| {args.size}² | {args.lights[0] * args.lights[1]} | {args.jobs} | {wall / 60:.1f} | {n / wall:.0f} "
          f"| {n * args.lights[0] * args.lights[1] / wall:.3g} | {mem.peak / 2**30:.2f} "
          f"| {', '.join(r.material.provenance.get('stages', []))} |")
    print(f"the peak at {mem.when / 60:.1f} min, GB per process (this one first): "
          + ", ".join(f"{b / 2**30:.2f}" for b in mem.parts if b > 50 * 2**20))


if __name__ == "__main__":
    main()
