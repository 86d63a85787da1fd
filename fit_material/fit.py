"""``fit-material fit CAPTURE -o MATERIAL``: from a capture folder to a material folder
(:func:`fitter.pipeline.fit_capture`)."""
from __future__ import annotations

from pathlib import Path

import click

from fitter.anchors import ANCHOR_STRIDE
from fitter.eta_pool import ETA_POOLING, pooled_eta_lines
from fitter.fit_output import DEFAULT_ATOMS, DENSE_LIMIT
from fitter.pipeline import SchedulerUnreachable, WorkerDied, fit_capture
from fitter.samples import summarize_exclusions

from .options import grid_options, lobes_option


@click.command()
@click.argument("capture", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("-o", "--output", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="material folder to write")
@click.option("--work", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="checkpoint folder (default: .MATERIAL.work beside the output)")
@click.option("--chunk", type=click.IntRange(min=1), default=4096, show_default=True,
              help="texels fitted at once (memory ∝ chunk × images)")
@click.option("--max-iter", "--iterations", "max_iter", type=click.IntRange(min=1), default=30, show_default=True,
              help="maximum σ/D fixed-point iterations (docs/method.md §5.5)")
@click.option("--tol", type=float, default=1e-4, show_default=True,
              help="stop when the mean relative change of the tables is below this")
@lobes_option
@click.option("--eta", type=click.FloatRange(min=1.0), default=None,
              help="fix η instead of fitting it")
@click.option("--eta-pooling", type=click.Choice(ETA_POOLING), default="median", show_default=True,
              help="how the texels of one material share η: the median of their own estimates, held "
                   "by the refit (with several cameras; one camera measures nothing to pool, and each "
                   "texel keeps its own), the profile likelihood of their misfits (for in-model "
                   "samples), or not at all (docs/fitting.md)")
@click.option("--pool-eta", "eta_pooling", flag_value="likelihood", help="--eta-pooling likelihood")
@click.option("--per-texel-eta", "eta_pooling", flag_value="none", help="--eta-pooling none")
@click.option("--eta-clusters", type=click.IntRange(min=1), default=1, show_default=True, metavar="K",
              help="materials in the sample for --eta-pooling (texels clustered by albedo and k_s)")
@click.option("--lobe-fallback/--no-lobe-fallback", default=True, show_default=True,
              help="a texel whose own lobe predicts its held-out samples better than its table "
                   "takes the lobe (flag parametric; docs/fitting.md)")
@click.option("--anchor-stride", type=click.IntRange(min=1), default=ANCHOR_STRIDE, show_default=True,
              metavar="S", help="fit in full only the texels whose row and column are multiples of S; "
                                "the others start from the nearest one and keep its η and lobe count "
                                "where their misfit matches (docs/fitting.md); 1: every texel in full")
@grid_options
@click.option("--no-synthesis", is_flag=True, help="keep the partial NDFs (fallback in unobserved bins)")
@click.option("--strict", is_flag=True, help="fail on any missing or corrupt image instead of excluding it")
@click.option("--restart", is_flag=True, help="ignore existing checkpoints")
@click.option("--keep-work", is_flag=True, help="keep the checkpoint folder after success")
@click.option("--dictionary", "atoms", type=click.IntRange(min=1), default=None, metavar="K",
              help="write K canonical NDFs with a per-texel index and rotation instead of one "
                   f"table per texel; the default above {DENSE_LIMIT} (256²) texels, with "
                   f"K = {DEFAULT_ATOMS} (one table per texel is 7.9 GB at 800²)")
@click.option("--dense", is_flag=True,
              help="one table per texel whatever the size (not with --dictionary)")
@click.option("-j", "--jobs", type=click.IntRange(min=-1), default=1, show_default=True,
              help="chunks fitted at once, on a local Dask cluster of JOBS worker processes (-1: one "
                   "per core; memory × jobs; see --chunk for how many chunks there are)")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="fit the chunks on the Dask cluster of this scheduler (tcp://HOST:8786); the "
                   "work folder must be on storage all its workers see")
def fit(capture, out, work, chunk, max_iter, tol, lobes, eta, eta_pooling, eta_clusters, lobe_fallback,
        anchor_stride, grid,
        no_synthesis, strict, restart, keep_work, atoms, dense, jobs, scheduler):
    """Fit per-texel partial NDFs, η, k_s and albedo to CAPTURE and write MATERIAL."""
    if eta is not None:
        eta_pooling = "none"      # a fixed η is every texel's already
    if jobs == 0:
        raise click.BadParameter("expected a number of processes ≥ 1, or -1 for one per core",
                                 param_hint="--jobs")
    if scheduler and jobs != 1:
        raise click.UsageError("give either -j/--jobs (a local cluster) or --scheduler (an existing one)")
    if dense and atoms is not None:
        raise click.UsageError("give either --dense or --dictionary K, not both")
    if dense:
        atoms = 0                 # fit_capture: 0 is one table per texel, None the size's default
    try:
        r = fit_capture(capture, out, work=work, chunk=chunk, max_iter=max_iter, tol=tol, lobes=lobes,
                        eta=eta, eta_pooling=eta_pooling, eta_clusters=eta_clusters, lobe_fallback=lobe_fallback,
                        anchor_stride=anchor_stride,
                        grid=grid, synthesis=not no_synthesis, strict=strict, restart=restart,
                        keep_work=keep_work, jobs=jobs, scheduler=scheduler, dictionary=atoms)
    except (WorkerDied, SchedulerUnreachable) as e:
        raise click.ClickException(str(e)) from e
    for line in summarize_exclusions(r.exclusions):
        click.echo(f"warning: {line}", err=True)
    mat = r.material
    click.echo(f"wrote {out}: {mat.width}x{mat.height} texels, mean coverage {mat.coverage.mean():.1%}, "
               f"{mat.provenance['iterations']} iterations, {' + '.join(mat.provenance['stages'])}")
    anchors = mat.provenance["anchors"]
    if anchors["stride"] > 1:
        click.echo(f"anchors every {anchors['stride']} texels: {anchors['followed']} of {mat.width * mat.height} "
                   f"texels kept their anchor's η and lobe count (the others were fitted in full)")
    for line in pooled_eta_lines(mat.provenance["options"].get("pooled_eta")):
        click.echo(line)
    for line in mat.provenance["undetermined"]:
        click.echo(f"note: not determined by the data: {line}", err=True)
    flagged = {k: v for k, v in mat.provenance["fit_flags"].items() if v}
    if flagged:
        click.echo("texels flagged (see quality.exr): " + ", ".join(f"{k} {v}" for k, v in flagged.items()))
    if "dictionary" in mat.provenance:
        d = mat.provenance["dictionary"]
        click.echo(f"dictionary: {d['atoms']} canonical NDFs, relative error {d['relative_error']:.1%}")
