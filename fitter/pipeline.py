"""The fit pipeline: from a capture folder to a material folder (``fit-material fit``).

Pipeline (docs/method.md §5-6): every image read once into the sample cache in the work
folder (:mod:`fitter.sample_cache`); per chunk of texels, its BRDF samples from the cache
and the partial fit
(:class:`fitter.partial.PartialNDFFit`); then, unless ``--no-synthesis`` is given,
synthesis (:mod:`fitter.synthesis`) completes the NDFs and :func:`fitter.refit.refit`
redoes σ, the observed bins, k_s and a_d with the completed tables, holding η
(docs/method.md §5.5).
:func:`fit_capture` runs it; ``fit-material fit`` is its command line.

η is one per material (``--eta-pooling``, docs/fitting.md "One η per material"): by
default, with several cameras, the refit holds each material's median of the partial
fit's per-texel η (:func:`fitter.eta_pool.pool_estimates`); with ``likelihood`` (``--pool-eta``)
a first pass records each texel's misfit over η and the whole fit holds the η of their
profile likelihood (:func:`fitter.eta_pool.pool_over_materials`); ``none`` keeps each
texel's own.

Resumable: each chunk's result is a checkpoint file in the work folder (``--work``, by
default ``.<MATERIAL>.work`` beside the output); a rerun with the same capture and
options skips finished chunks. The work folder is removed after a successful run unless
``--keep-work``.

Parallel: ``--jobs N`` fits N chunks at once on a local Dask cluster of N single-threaded
worker processes, and ``--scheduler ADDRESS`` sends the chunks to an existing Dask cluster
(:mod:`fitter.engine`); the workers write the same checkpoints; memory grows with N (a
local cluster is closed before the output, whose peak its workers' heaps would add to).
Synthesis's per-texel stage runs on the same engine (:mod:`fitter.synthesis_texels`); its
clustering and representatives run in this process.

Large samples: each stage's per-texel tables and masks are gathered from the
checkpoints into .npy memory maps in the work folder, and synthesis keeps its outputs
there (resuming from them). ``--dictionary K`` writes K canonical NDFs with a per-texel
index and rotation instead of one table per texel (7.9 GB of tables at 800² texels); above
:data:`~fitter.fit_output.DENSE_LIMIT` texels that is the default (:mod:`fitter.fit_output`),
``--dense`` keeps one table per texel.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microfacet.capture import Manifest
from microfacet.files import new_memmap, write_atomic, write_npz_atomic
from microfacet.grid import DEFAULT_GRID, NDFGrid
from microfacet.material import Material
from microfacet.streaming import read_rows, release

from .anchors import ANCHOR_STRIDE, check_stride
from .engine import ChunkEngine, SchedulerUnreachable, WorkerDied  # noqa: F401 (fit_material's errors)
from .eta_pool import ETA_POOLING, pool_estimates, pool_over_materials
from .fit_output import dense_material, dictionary_material, output_atoms, texel_maps
from .partial import PartialNDFFit
from .quality import flag_counts
from .refit import refit
from .sample_cache import cached_samples, write_sample_cache
from .samples import summarize_exclusions

#: The sample cache's folder in the work folder (:mod:`fitter.sample_cache`).
SAMPLES = "samples"

#: The documented fallback in unobserved bins (docs/fitting.md, "The shape prior").
FALLBACK = ("unobserved bins hold the per-texel fitted sum of sheared anisotropic GGX "
            "lobes (fitter.partial, docs/method.md §5 prior), normalised with the observed bins")

#: What a capture with one camera cannot determine (docs/method.md §4), said in the
#: provenance and the round trip's report.
ONE_VIEW = ("one camera: every light gives a texel one half vector, so its samples fix only the "
            "product of D and the view-dependent factors (Fresnel's rise, shadowing); η and the "
            "shadowing come from the shape prior, not from the data")

_ARRAYS = ("tables", "observed", "ks", "eta", "albedo", "ok", "residual", "eta_misfit", "parametric",
           "joint", "eta_determined", "albedo_held", "followed", "history")
# the checkpoints' layout: a work folder of another one is stale, not resumed
_WORK_FORMAT = 3


def _work_key(capture: Path, manifest: Manifest, options: dict) -> str:
    h = hashlib.sha256(json.dumps(manifest.to_json(), sort_keys=True).encode())
    h.update(json.dumps(options, sort_keys=True).encode())
    h.update(str(capture.resolve()).encode())
    h.update(f"checkpoints {_WORK_FORMAT}".encode())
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


def work_bytes(n: int, q: int, grid: NDFGrid, stages: int, synthesis: bool) -> int:
    """The work folder's size at the end of a fit of ``n`` texels × ``q`` images on
    ``grid``: per stage (the η search, the partial fit, the refit or second pass) its
    checkpoints and its gathered arrays, a float32 table and a bool mask per texel each
    (5 bytes a bin, twice), synthesis's maps (5 bytes a bin; its representatives, about
    one texel in 100, aside) and the sample cache (RGB float32 and a flag: 13 bytes a
    sample). A kept work folder measured 25.3 bytes a bin and 13.0 a sample
    (docs/benchmarks.md)."""
    return n * (grid.size * (10 * stages + 5 * synthesis) + 13 * q)


def _pools_median(eta_pooling: str, manifest: Manifest) -> bool:
    """Whether the fit pools the partial fit's η by material ("median", with several
    cameras: one camera measures nothing to pool), which takes a second stage."""
    return eta_pooling == "median" and manifest.n_cameras > 1


def _warn_if_short_of_space(work: Path, need: int) -> None:
    """Warn when the disk of ``work`` has less free than the ``need`` bytes
    (:func:`work_bytes`) that the folder does not hold yet: a full disk stops the fit
    midway (its checkpoints kept: the same command then resumes)."""
    held = sum(f.stat().st_size for f in work.rglob("*") if f.is_file())
    free = shutil.disk_usage(work).free
    if free < need - held:
        warnings.warn(f"{work}: this fit's work folder grows to about {_size(need)} and its disk has "
                      f"{_size(free)} free; give --work a folder on a bigger disk (a full disk stops "
                      f"the fit; the same command then resumes from its checkpoints)", stacklevel=3)


def _size(nbytes: int) -> str:
    return f"{nbytes / 1e9:.1f} GB" if nbytes >= 1e9 else f"{nbytes / 1e6:.1f} MB"


@dataclass(frozen=True)
class ChunkJob:
    """One chunk of texels of a stage, with everything a worker process needs to fit it
    and write its checkpoint (so it pickles: no closures)."""

    stage: str
    manifest: Manifest
    texels: slice
    checkpoint: Path
    grid: NDFGrid
    options: dict                        # PartialNDFFit / refit keyword arguments
    samples: Path                        # the sample cache (fitter.sample_cache) in the work folder
    completed: Path | None = None        # refit: synthesis's tables (.npy); the chunk reads its rows


def _fit_chunk(c: ChunkJob) -> Path:
    """Samples, fit (partial, or refit of ``c.completed``) and checkpoint of one chunk.
    BLAS runs single-threaded wherever the chunk runs: its thread count changes the
    order of the sums in matrix products, hence the last bits, and a chunk's result must
    not depend on where it ran (a Dask worker has one thread, this process as many as
    the cores)."""
    from threadpoolctl import threadpool_limits

    samples = cached_samples(c.samples, c.manifest, c.texels)
    with threadpool_limits(limits=1):
        fit = (PartialNDFFit(c.grid, **c.options).fit(samples) if c.completed is None
               else refit(samples, _completed_rows(c), c.grid, **c.options))
    write_npz_atomic(c.checkpoint, **{k: getattr(fit, f"{k}_") for k in _ARRAYS})
    return c.checkpoint


def _completed_rows(c: ChunkJob) -> np.ndarray:
    """The chunk's rows of synthesis's completed tables, read from the work folder (so a
    refit task carries a path through the scheduler, not 50 MB of tables), as
    (texels, n_theta, n_phi), a copy whose pages in the map are let go (:func:`read_rows`)."""
    return read_rows(c.completed, c.texels.start, c.texels.stop, np.float32).reshape(-1, *c.grid.shape)


def _tables_file(tables, path: Path, n: int, grid: NDFGrid) -> Path:
    """The file of synthesis's completed ``tables`` that refit chunks read
    (:func:`_completed_rows`): synthesis's own memory map at ``path``, flushed so that
    every worker sees it, or else (tables in memory) written there first."""
    path = path.absolute()
    if isinstance(tables, np.memmap) and Path(tables.filename).resolve() == path.resolve():
        tables.flush()
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_atomic(path, lambda f: np.save(f, np.asarray(tables, np.float32).reshape(n, grid.size)))


def cpu_count() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                   # not on Linux
        return os.cpu_count() or 1


def _run_chunks(stage, manifest, work, n, chunk, grid, options, engine=None, progress=True,
                completed=None):
    """Fit every chunk of texels of ``stage`` that has no checkpoint yet (on ``engine``, a
    :class:`fitter.engine.ChunkEngine`; default: in this process) from the sample cache in
    ``work`` (:func:`fitter.sample_cache.write_sample_cache`), then return the concatenated
    arrays of all chunks. A checkpoint is named by its texel range, so one written with
    another ``chunk`` is never mistaken for this one's."""
    from tqdm import tqdm
    def own(a, b):          # per-texel options (an η map, the joint texels) cut to the chunk's
        return {k: v[a:b] if isinstance(v, np.ndarray) else v for k, v in options.items()}

    # absolute: a Dask worker, perhaps on another machine, has its own working directory
    work = Path(work).absolute()
    chunks = [ChunkJob(stage, manifest, slice(a, min(a + chunk, n)),
                       work / f"{stage}_{a:09d}_{min(a + chunk, n):09d}.npz", grid, own(a, a + chunk),
                       work / SAMPLES, completed)
              for a in range(0, n, chunk)]
    todo = [c for c in chunks if not c.checkpoint.is_file()]
    engine = engine or ChunkEngine(progress=progress)
    with tqdm(total=len(chunks), initial=len(chunks) - len(todo), unit="chunk", disable=not progress,
              desc=f"{stage} ({len(chunks)} chunks of ≤{chunk} texels, {max(1, engine.workers(len(todo)))} "
                   f"at a time)") as bar:
        engine.run(todo, bar, "fitter.pipeline:_fit_chunk")
    return _gather(stage, chunks, work, n)


#: Per-texel arrays of a stage's result that are gathered into .npy memory maps in the
#: work folder (T × 3072 values each: 7.9 GB of tables at the paper's 800² texels).
_MAPPED = ("tables", "observed")


def _gather(stage, chunks, work, n):
    """The stage's result from its checkpoints, chunk by chunk: tables and masks as
    memory maps in ``work``, the rest in memory."""
    out, small, hist = {}, {k: [] for k in _ARRAYS if k not in _MAPPED + ("history",)}, []
    for c in chunks:
        with np.load(c.checkpoint, allow_pickle=False) as z:
            for k in _MAPPED:
                if k not in out:
                    out[k] = new_memmap(work / f"{stage}.{k}.npy", z[k].dtype, (n,) + z[k].shape[1:])
                out[k][c.texels] = z[k]
                release(out[k][c.texels])     # written: out of the resident set
            for k in small:
                small[k].append(z[k])
            hist.append(z["history"])
    out.update({k: np.concatenate(v) for k, v in small.items()})
    m = max(len(h) for h in hist)
    out["history"] = np.mean([np.pad(h, (0, m - len(h))) for h in hist], axis=0)
    return out


@dataclass
class FitResult:
    """What :func:`fit_capture` returns: the saved ``material``, the ``partial`` one of
    the partial fit (before synthesis, not saved), the merged image ``exclusions`` and
    ``stats`` (``iterations`` of the partial fit; ``synthesis``: its statistics;
    ``pooled_eta``: each material's η where it was pooled)."""

    material: Material
    partial: Material
    exclusions: dict
    stats: dict


def fit_capture(capture, out, *, work=None, chunk: int = 4096, max_iter: int = 30, tol: float = 1e-4,
                lobes: int | str = "auto", eta: float | None = None, grid: NDFGrid = DEFAULT_GRID,
                eta_pooling: str = "median", eta_clusters: int = 1, lobe_fallback: bool = True,
                anchor_stride: int = ANCHOR_STRIDE, synthesis: bool = True, strict: bool = False,
                restart: bool = False, keep_work: bool = False, jobs: int = 1,
                scheduler: str | None = None, dictionary: int | None = None, progress: bool = True) -> FitResult:
    """Fit the capture folder ``capture`` and write the material folder ``out``: the
    pipeline of the module docstring (docs/fitting.md).

    Parameters
    ----------
    capture : path
        A capture folder (docs/capture-folder.md).
    out : path
        The material folder to write (docs/material-folder.md), replaced atomically.
    work : path, optional
        The checkpoint folder (default ``.OUT.work`` beside ``out``); a rerun with the same
        capture and options resumes from it.
    chunk : int
        Texels fitted at once (memory grows with chunk × images). The fit's stopping test
        is per chunk, so ``chunk`` moves results within ``tol``.
    max_iter : int
        Most σ/D fixed-point iterations (docs/method.md §5.5).
    tol : float
        Stop when the mean relative change of the tables is below this.
    lobes : int or "auto"
        GGX lobes of the shape prior and fallback.
    eta : float, optional
        Fix η instead of fitting it.
    grid : NDFGrid
        The NDF table layout.
    eta_pooling : {"median", "likelihood", "none"}
        How the texels of one material share η (with ``eta`` None). "median": the partial
        fit's per-texel η (the joint fit's where it determines η, else the conservative
        rule of :mod:`fitter.eta_search`), then each material's median held by the refit
        (:func:`fitter.eta_pool.pool_estimates`), with several cameras; with one camera
        nothing is measured to pool (docs/method.md §4) and each texel keeps its own.
        "likelihood": a first pass records each texel's misfit over η, and the whole fit
        holds the η of their profile likelihood (:func:`fitter.eta_pool.pool_over_materials`).
        "none": each texel's own η.
    eta_clusters : int
        Materials in the sample, for ``eta_pooling`` (texels clustered by albedo and k_s).
    lobe_fallback : bool
        Texels whose own lobe predicts their held-out samples better than their table
        take the lobe (:mod:`fitter.validation`; flag ``parametric``).
    anchor_stride : int
        The partial fit's rounds in full only at texels whose row and column are
        multiples of this; the others start from their anchor's state and keep it where
        their misfit matches (:mod:`fitter.anchors`); 1: every texel in full.
    synthesis : bool
        Complete the NDFs by synthesis (docs/method.md §6) and refit.
    strict : bool
        Fail on any unusable image instead of excluding it.
    restart : bool
        Discard existing checkpoints.
    keep_work : bool
        Keep the work folder after success.
    jobs : int
        Chunks fitted at once: 1 in this process; N > 1 on a local Dask cluster of N worker
        processes (−1: one per core). The result does not depend on it.
    scheduler : str, optional
        Address of an existing Dask cluster's scheduler (``tcp://host:8786``) to fit the
        chunks on instead (:mod:`fitter.engine`); the work folder must be on storage its
        workers see. Not with ``jobs`` > 1.
    dictionary : int, optional
        Write that many canonical NDFs with a per-texel index and rotation instead of one
        table per texel (:func:`fitter.fit_output.dictionary_material`); 0: one table per
        texel whatever the size. Default (None): :func:`~fitter.fit_output.output_atoms`,
        the dictionary of ``DEFAULT_ATOMS`` above ``DENSE_LIMIT`` texels.
    progress : bool
        Show progress bars.

    Returns
    -------
    FitResult
        The saved material, the partial one, the image exclusions and the statistics.
    """
    if eta_pooling not in ETA_POOLING:
        raise ValueError(f"eta_pooling must be one of {', '.join(ETA_POOLING)}, got {eta_pooling!r}")
    if eta is not None:
        eta_pooling = "none"          # a fixed η is one for every texel already
    if jobs == -1:
        jobs = cpu_count()
    if jobs < 1:
        raise ValueError(f"jobs must be ≥ 1 or −1 (one per core), got {jobs}")
    check_stride(anchor_stride)
    if scheduler and jobs > 1:
        raise ValueError("give either jobs > 1 (a local cluster) or a scheduler, not both")
    capture, out = Path(capture), Path(out)
    manifest = Manifest.load(capture)
    options = {"max_iter": max_iter, "tol": tol, "lobes": lobes, "eta": eta, "eta_pooling": eta_pooling,
               "eta_clusters": eta_clusters, "lobe_fallback": lobe_fallback, "anchor_stride": anchor_stride,
               "grid": grid.to_json(),
               "strict": strict}
    work = Path(work) if work else out.parent / f".{out.name}.work"
    _prepare_work(work, _work_key(capture, manifest, options), restart)
    stages = 1 + (eta_pooling == "likelihood") + (synthesis or _pools_median(eta_pooling, manifest))
    _warn_if_short_of_space(work, work_bytes(int(np.prod(manifest.sample.texels)), len(manifest.images), grid,
                                             stages, synthesis))
    kw = dict(max_iter=max_iter, tol=tol, lobes=lobes, eta=eta, chunk=chunk, lobe_fallback=lobe_fallback)

    with ChunkEngine(jobs, scheduler, progress) as engine:     # one Dask client for all stages
        return _fit_stages(capture, out, manifest, work, grid, options, kw, strict, synthesis, dictionary,
                           keep_work, progress, engine)


def _fit_stages(capture, out, manifest, work, grid, options, kw, strict, synthesis, dictionary, keep_work,
                progress, engine) -> FitResult:
    """:func:`fit_capture`'s stages on ``engine``, after its checks."""
    w, h = manifest.sample.texels
    n = w * h

    def run(stage, completed=None, **extra):
        return _run_chunks(stage, manifest, work, n, kw["chunk"], grid, {**kw, **extra}, engine, progress,
                           completed)

    stats = {}
    # every image read once; its exclusion report is the capture's
    exclusions = write_sample_cache(capture, manifest, work / SAMPLES, strict, progress=progress)
    if options["eta_pooling"] == "likelihood":
        search = run("eta-search", eta_misfit=True, lobe_fallback=False)   # only its misfits count
        kw["eta"], clusters = pool_over_materials(search, options["eta_clusters"])
        stats["pooled_eta"] = options["pooled_eta"] = clusters
    pooled = _pools_median(options["eta_pooling"], manifest)
    first = run("fit", anchor_stride=options["anchor_stride"], anchor_pooled_eta=pooled)
    stats["iterations"] = len(first["history"])
    stats["followed"] = int(np.count_nonzero(first["followed"]))
    partial = dense_material(grid, first, texel_maps(first, w, h), w, h,
                        provenance={"stage": "partial", "capture": str(capture)})
    res, synthesized, confidence, stages = first, None, None, ["partial fit"]
    if pooled:              # the refit (or, without synthesis, a second pass) holds it
        kw["eta"], clusters = pool_estimates(first, options["eta_clusters"])
        stats["pooled_eta"] = options["pooled_eta"] = clusters
    elif kw["eta"] is None:  # docs/method.md §5: after synthesis steps 4-6, not 7 (η):
        kw["eta"] = np.asarray(first["eta"], np.float64)   # one round, no η search
    # at the held η the joint fit stays a candidate where the texel's own determined η
    kw["joint_texels"] = np.asarray(first["eta_determined"], bool)
    if synthesis:           # a_d that the partial fit held stays held (one round would free it)
        kw["held_albedo"] = np.where(np.asarray(first["albedo_held"], bool)[:, None], first["albedo"], np.nan)
        from .synthesis import synthesize

        result = synthesize(grid, first["tables"], first["observed"], progress=progress,
                            workdir=work / "synthesis", engine=engine)   # memory maps; resumable
        synthesized = np.asarray(result.synthesized, bool).reshape(n, *grid.shape)
        confidence = result.confidence
        stats["synthesis"] = result.stats
        res = run("refit", _tables_file(result.tables, work / "synthesis" / "tables.npy", n, grid))
        stages += ["synthesis", "refit"]
    elif pooled:
        res = run("pooled")
        stages += ["fit at the pooled η"]
    # the chunks are done: a local cluster's workers go now, not after the output, whose
    # peak memory theirs (each keeps its heap's high-water mark, fitter.heap) would add to
    engine.close()
    maps = texel_maps(res, w, h, confidence, pooled)
    provenance = {
        "source": "fit-material fit", "capture": str(capture), "stages": stages,
        "options": options, "fallback": None if synthesis else FALLBACK,
        "iterations": len(res["history"]),
        # the partial fit's texels that kept their anchor's state (fitter.anchors)
        "anchors": {"stride": options["anchor_stride"], "followed": stats["followed"]},
        "history": [float(x) for x in res["history"]],
        "texels_without_fit": int(np.count_nonzero(~res["ok"].astype(bool))),
        "fit_flags": flag_counts(maps["fit_flags"]),
        "cameras": manifest.n_cameras,
        "undetermined": [] if manifest.n_cameras > 1 else [ONE_VIEW],
        "exclusions": summarize_exclusions(exclusions)}
    atoms = output_atoms(n, dictionary)
    if atoms:
        mat = dictionary_material(grid, res, maps, w, h, atoms, provenance, progress)
    else:
        mat = dense_material(grid, res, maps, w, h, synthesized, provenance)
    mat.save(out)
    if not keep_work:      # the returned arrays may map files in it; POSIX keeps them readable
        shutil.rmtree(work, ignore_errors=True)
    return FitResult(mat, partial, exclusions, stats)
