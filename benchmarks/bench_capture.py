"""Simulated capture throughput and the wall time of a default capture (issue 3).

    .venv/bin/python benchmarks/bench_capture.py [--quick]

Rows: Mitsuba render only (SimulatedCamera, default resolution), and the full default
capture (scenes/rig.json, emulated GRBL and LED board at realistic timing, EXR writes,
journal, manifest, integrity check) for a Lambertian and a tabulated anisotropic GGX
sample (64 x 64 texels), in images per second and samples per second (texel × image:
each image holds one sample of every texel). Target: the default capture in under 2
minutes on 2 cores.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mitsuba_plugin  # noqa: F401,E402

from microfacet.procedural import tabulate_material  # noqa: E402
from rig.camera import SimulatedCamera  # noqa: E402
from rig.capture import run_capture  # noqa: E402
from rig.config import RigConfig  # noqa: E402
from rig.plan import make_plan  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="render rows only")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_capture_"))
    rig = RigConfig.load()
    n_plan = len(make_plan(rig))
    mat = tabulate_material("ggx", alpha_u=0.1, alpha_v=0.3, ks=0.5, albedo=(0.2, 0.2, 0.2),
                            texels=tuple(rig.sample().texels), pattern="concentric")
    mat.save(tmp / "ggx")
    rows = []
    for name, spec in (("diffuse", "diffuse:0.5"), ("tabulated GGX", tmp / "ggx")):
        cam = SimulatedCamera(rig, spec)
        cam.radiance([0.0, 0.0, 0.04], [0.01] * 3)
        n = 200
        t = time.perf_counter()
        for k in range(n):
            cam.radiance([0.001 * k - 0.1, 0.0, 0.04], [0.01] * 3)
        dt = time.perf_counter() - t
        rows.append((f"render only, {name}", n, dt))
    if not args.quick:
        for name, spec in (("diffuse", "diffuse:0.5"), ("tabulated GGX", tmp / "ggx")):
            out = tmp / f"cap_{name.replace(' ', '_')}"
            t = time.perf_counter()
            m = run_capture(out, spec, None, progress=False)
            rows.append((f"default capture, {name}", len(m.images), time.perf_counter() - t))
            print(f"{name}: driver recoveries during the capture: {len(m.rig['recoveries'])}")
    c = rig.camera()
    print(f"default rig: {c.width} x {c.height} px, {len(rig.gantry_positions())} gantry steps "
          f"x {rig.led_count} LEDs = {n_plan} images")
    texels = mat.width * mat.height           # each image gives every texel one sample
    print(f"{'case':34s} {'images':>7s} {'wall s':>8s} {'images/s':>9s} {'samples/s':>10s}")
    for case, n, dt in rows:
        print(f"{case:34s} {n:7d} {dt:8.2f} {n / dt:9.1f} {n * texels / dt:10.3g}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
