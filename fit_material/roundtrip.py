"""``fit-material roundtrip GT -o DIR`` and ``fit-material demo [-o DIR]``.

The round trip (:mod:`material_roundtrip`): simulated capture of a known ground truth, the
fit, the analytic baselines, held-out lights and novel views, and a report in DIR
(index.html, report.json, figures/). ``demo`` runs it on the embedded default ground
truth (``scenes/default_gt.json``, a procedural anisotropic satin) with settings sized
for a few minutes on two cores, and prints the summary table.
"""
from __future__ import annotations

import time
from pathlib import Path

import click

from fitter.eta_pool import ETA_POOLING, pooled_eta_lines
from material_roundtrip.config import (DEFAULT_GT, DEMO_RIG, DEMO_RIG_FILE, DEMO_TEXELS, RoundTripConfig,
                                       cameras_adding, parse_second_camera)
from material_roundtrip.report import format_table, noise_floor_line, reciprocity_line
from material_roundtrip.run import run_roundtrip

from .options import lobes_option


def _second_camera(ctx, param, value):
    if value is None:
        return None
    try:
        return parse_second_camera(value)
    except ValueError as e:
        raise click.BadParameter(str(e), ctx, param) from None


def _common(f):
    opts = [
        click.option("--geometry", type=click.Choice(["rig", "reference"]), default="rig", show_default=True,
                     help="capture geometry: the rig file's, or the fitter's reference geometry "
                          "(a 1 cm sample under 20 x 20 lights)"),
        click.option("--rig", type=click.Path(dir_okay=False), default=None,
                     help="rig description file (default scenes/rig.json)"),
        click.option("--capture", type=click.Choice(["mitsuba", "closed-form"]), default="mitsuba",
                     show_default=True, help="simulate the capture with Mitsuba through the rig's simulated camera "
                                             "or in closed form (exact, numpy)"),
        click.option("--noise", type=click.FloatRange(min=0.0), default=0.0, show_default=True,
                     help="relative sensor noise of the simulated capture"),
        click.option("--second-camera", default=None, metavar="ELEV_DEG[,AZIMUTH_DEG]", callback=_second_camera,
                     help="add a second camera to the geometry's: a copy of the primary camera (same "
                          "distance, size and field of view) at this elevation and, when given, azimuth "
                          "(degrees; the sample must fit its image: up to 65° on the default rig); the fit "
                          "uses both, held-out lights are compared per camera"),
        lobes_option,
        click.option("--eta-pooling", type=click.Choice(ETA_POOLING), default=RoundTripConfig.eta_pooling,
                     show_default=True, help="how a material's texels share η (fit --eta-pooling)"),
        click.option("--pool-eta", "eta_pooling", flag_value="likelihood", help="--eta-pooling likelihood"),
        click.option("--per-texel-eta", "eta_pooling", flag_value="none", help="--eta-pooling none"),
        click.option("--dictionary", type=click.IntRange(min=1), default=None, metavar="K",
                     help="fit --dictionary K: evaluate the fit written as K canonical NDFs"),
        click.option("--heldout-every", type=click.IntRange(min=2), default=5, show_default=True,
                     help="hold out every k-th light from the fit"),
        click.option("--resolution", type=click.IntRange(min=8), default=128, show_default=True,
                     help="novel-view image size (pixels)"),
        click.option("--spp", type=click.IntRange(min=1), default=256, show_default=True,
                     help="samples per pixel of each method's novel views"),
        click.option("--reference-spp", type=click.IntRange(min=1), default=1024, show_default=True,
                     help="samples per pixel of the ground truth's novel views (the reference)"),
        click.option("--no-render", is_flag=True, help="skip the Mitsuba novel views"),
        click.option("--export", is_flag=True,
                     help="also export the fit to glTF and MaterialX and report what the export loses "
                          "(docs/export.md)"),
        click.option("--quiet", is_flag=True, help="no progress output"),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def _config(geometry, rig, capture, noise, second_camera, lobes, eta_pooling, dictionary, heldout_every,
            resolution, spp, reference_spp, no_render, quiet, export, **extra) -> RoundTripConfig:
    """The RoundTripConfig of the options in :func:`_common` (plus ``extra`` fields)."""
    cameras = None if second_camera is None else cameras_adding(second_camera, geometry, rig)
    return RoundTripConfig(geometry=geometry, rig=rig, capture=capture, noise=noise, cameras=cameras, lobes=lobes,
                           eta_pooling=eta_pooling, dictionary=dictionary,
                           heldout_every=heldout_every, resolution=resolution, spp=spp,
                           reference_spp=reference_spp,
                           render=not no_render, export=export, progress=not quiet, **extra)


def _run(gt, out, config: RoundTripConfig) -> dict:
    t0 = time.perf_counter()
    summary = run_roundtrip(gt, out, config)
    click.echo("")
    click.echo(f"PSNR (dB) against the ground truth ({summary['ground_truth_name']}):")
    click.echo(format_table(summary["psnr_table"]))
    pooled = pooled_eta_lines(summary["fit"].get("pooled_eta"))
    for line in (noise_floor_line(summary), reciprocity_line(summary), *pooled):
        if line:
            click.echo(line)
    if "export" in summary:
        from material_roundtrip.export_stage import export_table
        click.echo("")
        click.echo("What the export loses, PSNR (dB):")
        click.echo(format_table(export_table(summary)))
    click.echo("")
    click.echo(f"report: {Path(out) / 'index.html'}  ({time.perf_counter() - t0:.0f} s)")
    return summary


@click.command()
@click.argument("gt", type=click.Path(exists=True))
@click.option("-o", "--output", "out", required=True, type=click.Path(file_okay=False),
              help="output folder for the capture, the fits and the report")
@click.option("--texels", type=(int, int), default=None, metavar="W H",
              help="texel grid (for a Mitsuba BSDF ground truth; default: the rig's)")
@_common
def roundtrip(gt, out, texels, **opts):
    """Capture GT in simulation, fit it, compare with the baselines and write a report.

    GT is a material folder, a material recipe (.json, as scenes/default_gt.json), a
    Mitsuba BSDF file such as an RGL measured material (.bsdf, rendered with Mitsuba's
    `measured`) or a Mitsuba XML file holding one <bsdf>.
    """
    _run(gt, out, _config(**opts, texels=tuple(texels) if texels else None))


@click.command()
@click.option("-o", "--output", "out", default="out/demo", show_default=True,
              type=click.Path(file_okay=False))
@_common
def demo(out, **opts):
    """The round trip on the embedded default ground truth (a procedural anisotropic
    satin, scenes/default_gt.json), sized for a few minutes on 2 cores, with fit's
    defaults. Its rig is scenes/rig_two_cameras.json (cameras at 45° and 75°) unless --rig
    is given."""
    given = opts["rig"] is not None
    if not given and opts["geometry"] == "rig":
        opts["rig"] = str(DEMO_RIG_FILE)
    _run(str(DEFAULT_GT), out, _config(**opts, texels=DEMO_TEXELS, rig_overrides={} if given else DEMO_RIG))
