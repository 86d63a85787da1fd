"""``fit-material fit CAPTURE -o MATERIAL``: from a capture folder to a material folder.

Pipeline (method.md §5-6): per chunk of texels, BRDF samples from the images
(:func:`fitter.samples.extract_samples`) and the partial fit
(:class:`fitter.partial.PartialNDFFit`); then, if :mod:`fitter.synthesis` exists and
``--no-synthesis`` is not given, synthesis completes the NDFs and :func:`fitter.partial.refit`
redoes σ, the observed bins, k_s and η with the completed tables (method.md §5.5).

Resumable: each chunk's result is a checkpoint file in the work folder (``--work``, by
default ``.<MATERIAL>.work`` beside the output); a rerun with the same capture and
options skips finished chunks. The work folder is removed after a successful run unless
``--keep-work``.
"""
from __future__ import annotations

import hashlib
import importlib
import json
import os
import shutil
from pathlib import Path

import click
import numpy as np

from microfacet.capture import Manifest
from microfacet.exr import atomic_path
from microfacet.grid import NDFGrid
from microfacet.material import Material

from .cli import lobes_option
from .partial import PartialNDFFit, refit
from .samples import extract_samples, merge_exclusions, summarize_exclusions

#: The documented fallback in unobserved bins (see README, "Fitting a capture").
FALLBACK = ("unobserved bins hold the per-texel fitted sum of sheared anisotropic GGX "
            "lobes (fitter.partial, method.md §5 prior), normalised with the observed bins")

_ARRAYS = ("tables", "observed", "ks", "eta", "albedo", "ok", "history")


def _save_npz(path: Path, **arrays):
    tmp = atomic_path(path)
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def _work_key(capture: Path, manifest: Manifest, options: dict) -> str:
    h = hashlib.sha256(json.dumps(manifest.to_json(), sort_keys=True).encode())
    h.update(json.dumps(options, sort_keys=True).encode())
    h.update(str(capture.resolve()).encode())
    return h.hexdigest()[:16]


def _prepare_work(work: Path, key: str, restart: bool) -> None:
    """Use ``work`` for checkpoints; stale ones (other capture or options) are removed."""
    meta = work / "work.json"
    if work.exists() and (restart or not meta.is_file()
                          or json.loads(meta.read_text()).get("key") != key):
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    if not meta.is_file():
        meta.write_text(json.dumps({"key": key}) + "\n")


def _run_chunks(stage: str, capture, manifest, work, n, chunk, fit_one, strict):
    """Run ``fit_one(samples, sel)`` over chunks of texels with checkpoints; returns the
    concatenated arrays and the merged exclusion report."""
    from tqdm import tqdm
    parts, exclusions = [], {}
    starts = list(range(0, n, chunk))
    for a in tqdm(starts, desc=f"{stage} ({len(starts)} chunks of ≤{chunk} texels)", unit="chunk"):
        sel = slice(a, min(a + chunk, n))
        ck = work / f"{stage}_{a:09d}.npz"
        if ck.is_file():
            with np.load(ck, allow_pickle=False) as z:
                part = {k: z[k] for k in z.files}
        else:
            samples = extract_samples(capture, manifest, texels=sel, strict=strict)
            fit = fit_one(samples, sel)
            part = {"tables": fit.tables_, "observed": fit.observed_, "ks": fit.ks_,
                    "eta": fit.eta_, "albedo": fit.albedo_, "ok": fit.ok_,
                    "history": fit.history_,
                    "exclusions": np.array(json.dumps(samples.exclusions))}
            _save_npz(ck, **part)
        exclusions = merge_exclusions(exclusions, json.loads(str(part["exclusions"])))
        parts.append(part)
    out = {k: np.concatenate([p[k] for p in parts]) for k in _ARRAYS if k != "history"}
    hist = [p["history"] for p in parts]
    m = max(len(h) for h in hist)
    out["history"] = np.mean([np.pad(h, (0, m - len(h))) for h in hist], axis=0)
    return out, exclusions


def _load_synthesis():
    try:
        return importlib.import_module("fitter.synthesis")
    except ModuleNotFoundError as e:
        if e.name == "fitter.synthesis":
            return None
        raise


@click.command()
@click.argument("capture", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("-o", "--output", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="material folder to write")
@click.option("--work", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="checkpoint folder (default: .MATERIAL.work beside the output)")
@click.option("--chunk", type=click.IntRange(min=1), default=4096, show_default=True,
              help="texels fitted at once (memory ∝ chunk × images)")
@click.option("--iterations", type=click.IntRange(min=1), default=30, show_default=True,
              help="maximum σ/D fixed-point iterations (method.md §5.5)")
@click.option("--tol", type=float, default=1e-4, show_default=True,
              help="stop when the mean relative change of the tables is below this")
@lobes_option
@click.option("--eta", type=click.FloatRange(min=1.0), default=None,
              help="fix η instead of fitting it")
@click.option("--grid", "grid_shape", type=(int, int), default=(32, 96), show_default=True,
              metavar="NTHETA NPHI", help="NDF table layout")
@click.option("--no-synthesis", is_flag=True, help="keep the partial NDFs (fallback in unobserved bins)")
@click.option("--strict", is_flag=True, help="fail on any missing or corrupt image instead of excluding it")
@click.option("--restart", is_flag=True, help="ignore existing checkpoints")
@click.option("--keep-work", is_flag=True, help="keep the checkpoint folder after success")
def fit(capture, out, work, chunk, iterations, tol, lobes, eta, grid_shape, no_synthesis,
        strict, restart, keep_work):
    """Fit per-texel partial NDFs, η, k_s and albedo to CAPTURE and write MATERIAL."""
    manifest = Manifest.load(capture)
    grid = NDFGrid(*grid_shape)
    w, h = manifest.sample.texels
    n = w * h
    options = {"iterations": iterations, "tol": tol, "lobes": lobes, "eta": eta,
               "grid": grid.to_json(), "strict": strict}
    work = work or out.parent / f".{out.name}.work"
    _prepare_work(work, _work_key(capture, manifest, options), restart)
    kw = dict(n_iter=iterations, tol=tol, n_lobes=lobes, eta=eta, chunk=chunk)

    res, exclusions = _run_chunks("fit", capture, manifest, work, n, chunk,
                                  lambda s, sel: PartialNDFFit(grid, **kw).fit(s), strict)
    for line in summarize_exclusions(exclusions):
        click.echo(f"warning: {line}", err=True)
    synthesized = confidence = None
    synthesis = None if no_synthesis else _load_synthesis()
    stages = ["partial fit"]
    if synthesis is not None:
        result = synthesis.synthesize(grid, res["tables"], res["observed"])
        completed = np.asarray(result.tables, np.float32).reshape(n, *grid.shape)
        synthesized = np.asarray(getattr(result, "synthesized", None)).reshape(n, *grid.shape) \
            if getattr(result, "synthesized", None) is not None else None
        confidence = getattr(result, "confidence", None)
        res, _ = _run_chunks("refit", capture, manifest, work, n, chunk,
                             lambda s, sel: refit(s, completed[sel], grid, **kw), strict)
        stages += ["synthesis", "refit"]
    elif not no_synthesis:
        click.echo("note: fitter.synthesis not available; unobserved bins use the fallback", err=True)

    observed = res["observed"].astype(bool)
    mat = Material(
        grid=grid, ndf=res["tables"], ndf_index=np.arange(n).reshape(h, w), rotation=0.0,
        ks=np.maximum(res["ks"], 0.0).reshape(h, w, 3), eta=np.maximum(res["eta"], 1.0).reshape(h, w),
        albedo=np.clip(res["albedo"], 0.0, 1.0).reshape(h, w, 3),
        coverage=observed.reshape(n, -1).mean(1).reshape(h, w), observed=observed,
        synthesized=synthesized,
        confidence=None if confidence is None else np.asarray(confidence, np.float32).reshape(h, w),
        provenance={"source": "fit-material fit", "capture": str(capture), "stages": stages,
                    "options": options, "fallback": None if synthesis else FALLBACK,
                    "iterations": len(res["history"]),
                    "history": [float(x) for x in res["history"]],
                    "texels_without_fit": int(np.count_nonzero(~res["ok"].astype(bool))),
                    "exclusions": summarize_exclusions(exclusions)})
    mat.save(out)
    if not keep_work:
        shutil.rmtree(work, ignore_errors=True)
    click.echo(f"wrote {out}: {w}x{h} texels, mean coverage {mat.coverage.mean():.1%}, "
               f"{len(res['history'])} iterations, {' + '.join(stages)}")
