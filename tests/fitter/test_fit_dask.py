"""The fit's chunks on Dask (fitter.engine): a local cluster of 2 workers (``-j 2``) and
an existing cluster (``--scheduler``) give the arrays of one process, also when a worker
dies mid-chunk; retries that run out and an unreachable scheduler are clear errors."""
from __future__ import annotations

import os

import dask
import numpy as np
import psutil
import pytest
from dask.distributed import Client, LocalCluster

import fitter.engine as engine
import fitter.pipeline as pipeline
from fit_material.main import main
from fitter.pipeline import WorkerDied, fit_capture
from microfacet.material import Material
from microfacet.procedural import tabulate_material
from microfacet.reference import test_manifest, write_reference_capture

CHUNK = 16                       # 8 × 8 texels: 4 chunks per stage
#: The arrays that must not depend on where the chunks ran.
ARRAYS = ("ndf", "ks", "albedo", "eta", "fit_flags", "observed", "synthesized", "fit_residual")


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cap")
    mat = tabulate_material("ggx", 0.15, 0.3, rotation_deg=30, eta=1.5, ks=0.2,
                            albedo=(0.4, 0.3, 0.2), texels=(8, 8), pattern="concentric")
    write_reference_capture(folder, test_manifest(texels=(8, 8), lights=(10, 10)), mat)
    return folder


@pytest.fixture(scope="module")
def reference(capture, tmp_path_factory):
    """``-j 1``: every chunk in this process, no Dask; partial fit, synthesis, refit."""
    return fit_capture(capture, tmp_path_factory.mktemp("ref") / "m", chunk=CHUNK, progress=False)


@pytest.fixture(scope="module")
def cluster():
    """An existing cluster of 2 single-threaded worker processes, shared by the tests;
    a task is run again once after its worker dies (dask's default is 3 times), so
    that running out of retries takes two deaths, not four."""
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, memory_limit=0,
                          dashboard_address=":0") as c, Client(c) as client:
            yield c, client


def _assert_same(a: Material, b: Material):
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        assert x is None or np.array_equal(x, y), name


def _killer(marker, start, stage="fit", every=False):
    """A chunk task that kills its worker process (``os._exit``) halfway through the
    chunk ``start`` of ``stage``, after reading its samples and before its checkpoint:
    the first time only (recorded, with the worker's pid, in ``marker``), or ``every``
    time. Other chunks run as usual. A closure, so Dask sends it by value to the workers."""
    task, read = engine._task, pipeline.cached_samples

    def kill_once(name, chunk):
        if chunk.stage == stage and chunk.texels.start == start and (every or not marker.exists()):
            if stage != "synthesis":
                read(chunk.samples, chunk.manifest, chunk.texels)
            with open(marker, "a") as f:
                f.write(f"{os.getpid()}\n")
            os._exit(1)
        return task(name, chunk)
    return kill_once


def test_two_local_workers_give_the_arrays_of_one_process(capture, reference, tmp_path, monkeypatch):
    """``jobs=2``: a LocalCluster of 2 worker processes fits every chunk of the partial
    fit and of the refit (this process fits none: its ``_fit_chunk`` fails) and the
    material is identical to ``-j 1``'s."""
    def not_here(c):
        raise AssertionError(f"chunk {c.texels} fitted in the client's process")
    monkeypatch.setattr(pipeline, "_fit_chunk", not_here)
    workers_at_output, dense = [], pipeline.dense_material

    def counting(*args, **kwargs):       # the partial material after the fit, the material last
        workers_at_output.append(len(psutil.Process().children(recursive=True)))
        return dense(*args, **kwargs)
    monkeypatch.setattr(pipeline, "dense_material", counting)
    work = tmp_path / "work"
    r = fit_capture(capture, tmp_path / "m", work=work, keep_work=True, chunk=CHUNK, jobs=2, progress=False)
    assert len(list(work.glob("fit_*.npz"))) == len(list(work.glob("refit_*.npz"))) == 4
    # the 2 workers are gone before the output, whose memory peak theirs would add to
    # (child processes: the workers, and multiprocessing's helpers, which stay)
    assert workers_at_output[0] - workers_at_output[-1] == 2
    _assert_same(r.material, reference.material)
    _assert_same(Material.load(tmp_path / "m"), reference.material)
    assert np.array_equal(r.partial.ndf, reference.partial.ndf)


def test_a_worker_killed_mid_chunk_is_retried_to_the_same_result(capture, reference, cluster, tmp_path,
                                                                 monkeypatch):
    """A worker dies while it fits a chunk: the scheduler runs the chunk again on a live
    worker (the nanny restarts the dead one), the run finishes, and the material is
    identical to ``-j 1``'s; the work folder holds only whole checkpoints."""
    c, client = cluster
    marker = tmp_path / "killed"
    monkeypatch.setattr(engine, "_task", _killer(marker, start=CHUNK))
    work = tmp_path / "work"
    r = fit_capture(capture, tmp_path / "m", work=work, keep_work=True, chunk=CHUNK,
                    scheduler=c.scheduler_address, progress=False)
    pids = marker.read_text().split()
    assert len(pids) == 1                                  # it did die, once
    alive = client.run(os.getpid)
    assert int(pids[0]) not in alive.values()              # that process is gone
    _assert_same(r.material, reference.material)
    checkpoints = sorted(p.name for p in work.iterdir() if p.name.startswith(("fit_", "refit_")))
    assert len(checkpoints) == 8 and all(p.endswith(".npz") for p in checkpoints)
    for p in checkpoints:
        with np.load(work / p) as z:
            assert z["tables"].shape[0] == CHUNK


def test_a_chunk_whose_worker_always_dies_stops_with_worker_died(capture, cluster, tmp_path, monkeypatch):
    """When a chunk's worker dies on every try, the run stops with WorkerDied (not a
    hang, not Dask's own error), naming the stage and the work folder; the chunks
    finished are kept there for a rerun."""
    c, client = cluster
    marker = tmp_path / "killed"
    monkeypatch.setattr(engine, "_task", _killer(marker, start=0, every=True))
    work = tmp_path / "work"
    with pytest.raises(WorkerDied, match="fit stage") as e:
        fit_capture(capture, tmp_path / "m", work=work, chunk=CHUNK, scheduler=c.scheduler_address,
                    synthesis=False, progress=False)
    assert str(work) in str(e.value)
    assert len(marker.read_text().split()) == 2            # the first try and one retry
    assert not (work / f"fit_{0:09d}_{CHUNK:09d}.npz").exists()
    assert not (tmp_path / "m").exists()
    client.wait_for_workers(2, timeout=60)                 # the nannies restart the dead ones


def test_cli_scheduler_fits_on_an_existing_cluster(capture, reference, cluster, tmp_path, capsys):
    """``fit-material fit --scheduler ADDRESS`` end to end: the same material as ``-j 1``,
    and the dashboard's address printed once."""
    c, client = cluster
    out = tmp_path / "m"
    code = 0
    try:
        main(["fit", str(capture), "-o", str(out), "--chunk", str(CHUNK), "--scheduler", c.scheduler_address])
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    assert code == 0, err
    assert err.count("Dask dashboard: http") == 1
    _assert_same(Material.load(out), reference.material)


def test_a_two_camera_fit_pools_eta_on_the_cluster_as_in_one_process(cluster, tmp_path):
    """Two cameras: the refit holds the pooled η and takes per-texel options (the η map,
    the texels offered their joint fit) cut to each chunk; on the cluster its arrays are
    those of one process."""
    from capture_util import write_two_camera_capture
    mat = tabulate_material("ggx", 0.2, 0.35, rotation_deg=30, eta=1.6, ks=0.3, albedo=(0.4, 0.3, 0.2),
                            texels=(4, 4), pattern="checker", squares=2)
    folder = write_two_camera_capture(tmp_path / "two", mat, (4, 4), (8, 8))
    one = fit_capture(folder, tmp_path / "one", chunk=4, progress=False).material
    c, _ = cluster
    two = fit_capture(folder, tmp_path / "two_m", chunk=4, scheduler=c.scheduler_address, progress=False).material
    assert "pooled_eta" in one.provenance["options"] and np.ptp(one.eta) == 0
    _assert_same(one, two)


def test_cli_unreachable_scheduler_is_a_clear_error(capture, tmp_path, capsys, monkeypatch):
    """A scheduler address where nothing listens: exit status 1 and a message naming the
    address, after the (here shortened) connect timeout; ``-j`` with ``--scheduler`` is a
    usage error."""
    monkeypatch.setattr(engine, "CONNECT_TIMEOUT", "1s")
    address = "tcp://127.0.0.1:9"                          # the discard port: nobody listens
    codes = []
    for extra in ([], ["-j", "2"]):
        try:
            main(["fit", str(capture), "-o", str(tmp_path / "m"), "--scheduler", address] + extra)
            codes.append(0)
        except SystemExit as e:
            codes.append(e.code)
        err = capsys.readouterr().err
        if not extra:
            assert "Error:" in err and address in err
        else:
            assert "--scheduler" in err
    assert codes == [1, 2]
    assert not (tmp_path / "m").exists()


def _synthesis_inputs(folder):
    """Partial tables of a 16 × 16 concentric brushed metal as memory maps (what the
    pipeline hands synthesis): 4 chunks of 64 texels."""
    from synthesis_testdata import default_manifest, partial_capture

    from microfacet.grid import NDFGrid
    grid = NDFGrid(16, 48)
    mat = tabulate_material("ggx", 0.08, 0.35, texels=(16, 16), grid=grid, pattern="concentric")
    pc = partial_capture(mat, default_manifest((16, 16), 0.04), noise=0.01, scale_range=(0.5, 2.0), seed=1)
    for name, a in (("tables", pc.tables), ("observed", pc.observed)):
        np.save(folder / f"{name}.npy", a)
    return grid, np.load(folder / "tables.npy", mmap_mode="r+"), np.load(folder / "observed.npy", mmap_mode="r+")


def test_synthesis_texels_on_two_workers_give_the_arrays_of_one_process(cluster, tmp_path, monkeypatch):
    """Synthesis's per-texel stage (fitter.synthesis_texels) as tasks on an existing
    cluster: identical outputs to this process's, also when a worker dies mid-chunk, and
    no chunk checkpoint left behind."""
    from fitter.synthesis import synthesize

    c, client = cluster
    grid, tables, observed = _synthesis_inputs(tmp_path)
    here = synthesize(grid, tables, observed, progress=False, workdir=tmp_path / "here", chunk=64)
    marker = tmp_path / "killed"
    monkeypatch.setattr(engine, "_task", _killer(marker, start=64, stage="synthesis"))
    with engine.ChunkEngine(scheduler=c.scheduler_address, progress=False) as e:
        there = synthesize(grid, tables, observed, progress=False, workdir=tmp_path / "there", chunk=64,
                           engine=e)
    assert len(marker.read_text().split()) == 1             # a worker did die, once
    for name in ("tables", "synthesized", "confidence", "complete"):
        assert np.array_equal(np.asarray(getattr(here, name)), np.asarray(getattr(there, name))), name
    assert here.stats["distance_evaluations"] == there.stats["distance_evaluations"]
    assert not list((tmp_path / "there").glob("texels_*.npz"))


def test_the_dashboard_is_served(cluster):
    """The dashboard whose address a run prints answers (bokeh is installed)."""
    import urllib.request

    c, client = cluster
    with urllib.request.urlopen(client.dashboard_link, timeout=30) as r:
        assert r.status == 200 and b"Dask" in r.read()




def test_workers_keep_freed_memory():
    """Every task keeps freed memory in its worker (fitter.heap), whatever the sending
    process does and whatever the nanny's MALLOC_TRIM_THRESHOLD_ (which halves the
    fit's speed: fitter.engine._task)."""
    def kept():
        from fitter import heap
        return heap.is_kept()

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, memory_limit=0,
                      dashboard_address=":0") as c, Client(c) as client:
        assert not any(client.run(kept).values())
        assert client.submit(engine._task, "builtins:len", [1, 2], pure=False).result() == 2
        assert all(client.run(kept).values())


def test_local_workers_start_with_one_malloc_arena():
    """``-j N``'s workers are spawned with MALLOC_ARENA_MAX=1 (fitter.engine.ONE_ARENA): in
    the environment the worker process started with (/proc/self/environ, which glibc
    reads; set later, it would be ignored), not only in os.environ; and the setting does
    not stay in this process's Dask configuration."""
    def started_with():
        with open("/proc/self/environ", "rb") as f:
            return dict(v.split(b"=", 1) for v in f.read().split(b"\0") if b"=" in v).get(b"MALLOC_ARENA_MAX")

    if not os.path.exists("/proc/self/environ"):
        pytest.skip("no /proc (not Linux)")
    before = dask.config.get("distributed.nanny.pre-spawn-environ")
    client = engine.make_client(jobs=1)
    try:
        assert list(client.run(started_with).values()) == [b"1"]
    finally:
        engine.close_client(client)
    assert dask.config.get("distributed.nanny.pre-spawn-environ") == before
