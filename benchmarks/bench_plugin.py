"""Render time of tabulated_microfacet against Mitsuba's built-in roughconductor on the
same scene, resolution and spp (llvm_ad_rgb), and the memory of a loaded material.


    python benchmarks/bench_plugin.py [--resolution 320 240] [--spp 64] [--repeats 5]

The ratio is measured in one run: both BSDFs render the same preview scene after a
warm-up render (kernel compilation is excluded), interleaved, best of N.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import drjit as dr
import mitsuba_plugin  # noqa: F401
import mitsuba as mi
import numpy as np

from microfacet import ops
from microfacet.procedural import tabulate_material
from mitsuba_plugin.scenes import preview_scene


def render_seconds(scene, spp, seed):
    t = time.perf_counter()
    dr.eval(mi.render(scene, spp=spp, seed=seed))
    dr.sync_thread()
    return time.perf_counter() - t


def best_times(scenes, spp, repeats):
    """Best-of-N render time of each scene, the scenes interleaved so that a busy
    machine slows them alike; the first (compiling) render is not timed."""
    for s in scenes:
        render_seconds(s, spp, 0)
    times = [[render_seconds(s, spp, i) for s in scenes] for i in range(repeats)]
    return np.min(times, axis=0)


def material_bytes(bsdf) -> int:
    arrays = [bsdf.ndf.array, bsdf.ks.array, bsdf.albedo.array, bsdf.eta.array,
              bsdf.rotation.array, bsdf.ndf_index, bsdf.sigma, bsdf.pmf, bsdf.alias_prob,
              bsdf.alias_index, bsdf.spec_weight]
    return sum(4 * dr.width(a) for a in arrays)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", type=int, nargs=2, default=(320, 240))
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    au, av, eta = 0.15, 0.45, 1.5
    ks = float(ops.fresnel_dielectric(ops.NP, 1.0, eta))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = str(Path(tmp) / "ggx")
        tabulate_material("ggx", au, av, eta=eta, ks=ks).save(folder)
        ref = {"type": "roughconductor", "distribution": "ggx", "alpha_u": au, "alpha_v": av,
               "eta": eta, "k": 0.0}
        tab = {"type": "tabulated_microfacet", "filename": folder}
        for light in ("point", "envmap"):
            t_ref, t_tab = best_times([mi.load_dict(preview_scene(b, light, args.resolution))
                                       for b in (ref, tab)], args.spp, args.repeats)
            rows.append((light, t_ref, t_tab, t_tab / t_ref))

        print(f"\nRender time, {mi.variant()}, {args.resolution[0]}x{args.resolution[1]}, "
              f"{args.spp} spp, best of {args.repeats}")
        print(f"{'light':8} {'roughconductor s':>17} {'tabulated s':>12} {'ratio':>7}")
        for light, a, b, r in rows:
            print(f"{light:8} {a:17.3f} {b:12.3f} {r:7.2f}")

        print("\nMemory of a loaded material (device arrays)")
        print(f"{'texels':>10} {'NDF tables':>10} {'MiB':>9} {'bytes/texel':>12}")
        for n, k in ((64, 1), (256, 1), (512, 16), (800, 256)):
            f = str(Path(tmp) / f"m{n}")
            m = tabulate_material("satin2", 0.1, 0.3, texels=(n, n), pattern="concentric")
            if k > 1:  # a dictionary of k tables, as synthesis produces
                m.ndf = np.repeat(m.ndf, k, axis=0)
                m.ndf_index = (np.arange(n * n) % k).reshape(n, n)
            m.save(f)
            b = mi.load_dict({"type": "tabulated_microfacet", "filename": f})
            total = material_bytes(b)
            print(f"{n * n:10d} {k:10d} {total / 2**20:9.2f} {total / (n * n):12.1f}")


if __name__ == "__main__":
    main()
