"""Round-trip benchmark (issue 6): the embedded default ground truth and the three RGL
measured materials (../shared/data/rgl, skipped when absent) through the simulated rig,
the fit and the baselines; prints the PSNR table (held-out lights and novel views per
method) and the wall time, and writes each report under OUT/<name>/.

    .venv/bin/python benchmarks/bench_roundtrip.py [--out out/bench_roundtrip] [--texels 32 32]
        [--rig FILE] [--second-camera ELEV_DEG[,AZIMUTH_DEG]] [--no-lobe-fallback] [--reciprocal]

``--reciprocal`` renders each RGL material through Mitsuba's ``reciprocal`` wrapper
(mitsuba_plugin.reciprocal: ½ (f(i, o) + f(o, i))) everywhere, the rig's capture and the
novel views alike: the closest reciprocal material, which a reciprocal model can match.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fitter.eta_pool import ETA_POOLING  # noqa: E402
from fitter.heap import keep_freed_memory  # noqa: E402
from material_roundtrip.config import (DEFAULT_GT, DEMO_RIG, DEMO_RIG_FILE, DEMO_TEXELS, FIT, RGL_DIR,  # noqa: E402
                                       RoundTripConfig, cameras_adding, parse_second_camera)
from material_roundtrip.report import format_table, noise_floor_line, reciprocity_line  # noqa: E402
from material_roundtrip.run import run_roundtrip  # noqa: E402


def _second_camera(text: str) -> dict:
    try:
        return parse_second_camera(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _reciprocal_xml(bsdf: Path, out: Path) -> Path:
    """A Mitsuba XML ground truth: the measured file ``bsdf`` inside ``reciprocal``."""
    out.mkdir(parents=True, exist_ok=True)
    xml = out / f"{bsdf.stem}.xml"
    xml.write_text(f'<bsdf version="3.0.0" type="reciprocal">\n  <bsdf type="measured">\n'
                   f'    <string name="filename" value="{bsdf.resolve()}"/>\n  </bsdf>\n</bsdf>\n')
    return xml


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_roundtrip"))
    ap.add_argument("--texels", type=int, nargs=2, default=DEMO_TEXELS,
                    help="texel grid (the default ground truth is re-tabulated at this size)")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--spp", type=int, default=RoundTripConfig.spp)
    ap.add_argument("--reference-spp", type=int, default=RoundTripConfig.reference_spp)
    ap.add_argument("--eta-pooling", choices=ETA_POOLING, default=RoundTripConfig.eta_pooling,
                    help="how a material's texels share η (fit --eta-pooling)")
    ap.add_argument("--pool-eta", dest="eta_pooling", action="store_const", const="likelihood",
                    help="--eta-pooling likelihood (fit --pool-eta)")
    ap.add_argument("--only", nargs="*", default=None, help="names to run (default, or RGL file stems)")
    ap.add_argument("--rig", default=str(DEMO_RIG_FILE),
                    help="rig file (default: the demo's, scenes/rig_two_cameras.json; the seed's one camera: "
                         "scenes/rig.json)")
    ap.add_argument("--no-lobe-fallback", action="store_true",
                    help="keep every texel's table (no held-out choice of its lobe; fitter.validation)")
    ap.add_argument("--second-camera", type=_second_camera, default=None, metavar="ELEV_DEG[,AZIMUTH_DEG]",
                    help="add a second camera to the rig's: a copy of the primary one at this elevation "
                         "(and azimuth), same distance and size")
    ap.add_argument("--reciprocal", action="store_true",
                    help="the RGL materials made reciprocal, ½ (f(i, o) + f(o, i)) (docs/roundtrip.md)")
    args = ap.parse_args(argv)
    keep_freed_memory()           # as fit-material does (fitter.heap)

    cases = [("default", str(DEFAULT_GT))]
    if RGL_DIR.is_dir():
        cases += [(p.stem, str(_reciprocal_xml(p, Path(args.out)) if args.reciprocal else p))
                  for p in sorted(RGL_DIR.glob("*.bsdf"))]
    else:
        print(f"skipping the RGL materials: {RGL_DIR} is absent")
    if args.only:
        unknown = sorted(set(args.only) - {c[0] for c in cases})
        if unknown:
            ap.error(f"--only: no ground truth named {', '.join(unknown)}; "
                     f"choose from {', '.join(c[0] for c in cases)}")
        cases = [c for c in cases if c[0] in args.only]

    cameras = None if args.second_camera is None else cameras_adding(args.second_camera, rig=args.rig)
    rows, results = {}, {}
    for name, gt in cases:
        cfg = RoundTripConfig(rig_overrides=DEMO_RIG, texels=tuple(args.texels),
                              resolution=args.resolution, spp=args.spp,
                              reference_spp=args.reference_spp, eta_pooling=args.eta_pooling, progress=False,
                              cameras=cameras, rig=args.rig, lobe_fallback=not args.no_lobe_fallback)
        t0 = time.perf_counter()
        s = run_roundtrip(gt, Path(args.out) / name, cfg)
        wall = time.perf_counter() - t0
        results[name] = {"psnr_table": s["psnr_table"], "wall_s": wall,
                         "held_out_per_camera": {c: {n: v["psnr"] for n, v in mm.items()}
                                                 for c, mm in s.get("held_out_lights_per_camera", {}).items()},
                         "views_noise_floor": {k: v["psnr"] for k, v in s.get("views_noise_floor", {}).items()},
                         "ndf_errors": s.get("ndf_errors"), "timings_s": s["timings_s"],
                         "ground_truth_reciprocity": s.get("ground_truth_reciprocity")}
        print(f"\n== {name} ({gt}), {wall:.0f} s")
        print(format_table(s["psnr_table"]))
        print(noise_floor_line(s))
        print(reciprocity_line(s))
        if "held_out_lights_per_camera" in s:
            print("held-out lights per camera (dB):")
            print(format_table({f"{c}: {n}": {"held-out lights": v["psnr"]}
                                for c, mm in s["held_out_lights_per_camera"].items() for n, v in mm.items()}))
        t = s["psnr_table"]
        beats = {k: all(t[FIT][k] > t[m][k] for m in t if m != FIT) for k in t[FIT]}
        print("tabulated beats every baseline: " + ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in beats.items()))
        rows[name] = {k: t[FIT][k] - max(t[m][k] for m in t if m != FIT) for k in t[FIT]}
    print("\nmargin of the tabulated fit over the best baseline (dB):")
    print(format_table(rows))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
