"""Dask distributed as the engine for a stage's chunks (``fit-material fit -j N`` with
N > 1, or ``--scheduler ADDRESS``; docs/fitting.md, "Parallel: ``-j N`` and Dask").

A chunk is one task: the worker reads the capture and writes the chunk's checkpoint
into the work folder itself (atomically, :func:`microfacet.files.write_npz_atomic`), and
the task returns only the checkpoint's path. So the work folder is the only shared
state: it must be on storage every worker sees, and resuming is the same as in one
process (a chunk with a checkpoint is not submitted again).

Failures. A worker that dies mid-task (out of memory, killed) is noticed by the
scheduler, which runs the task again on another worker, up to
``distributed.scheduler.allowed-failures`` times (dask's default: 3); beyond that the
run stops with :class:`WorkerDied`, naming the work folder where the finished chunks
are kept. A task that raises is resubmitted :data:`RETRIES` times before its error is
raised here.

:class:`ChunkEngine` makes the client only when a stage has chunks to fit, and one for
the whole run: a ``LocalCluster`` of ``jobs`` single-threaded worker processes, or a
client of an existing cluster's scheduler.
"""
from __future__ import annotations

import sys
import uuid

from . import heap

#: Resubmissions of a task that raised (an I/O error on shared storage may pass on a
#: second try; a deterministic error, such as a missing image with ``--strict``, is
#: raised after 1 + RETRIES tries). Worker deaths are counted by the scheduler instead.
RETRIES = 2

#: How long to try to reach the scheduler of ``--scheduler`` before giving up.
CONNECT_TIMEOUT = "20s"


class WorkerDied(RuntimeError):
    """A worker process died (out of memory, killed) and the chunk's retries are used up;
    the message says which stage, what to do and where the finished chunks are kept."""


class SchedulerUnreachable(RuntimeError):
    """The Dask scheduler of ``--scheduler`` could not be reached; the message names its
    address."""


#: A worker's thread pools: one thread each (a worker fits one chunk at a time on one
#: core, and the workers already use the cores); set before the worker imports numpy.
_ONE_THREAD = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
#: A worker's malloc: one arena. A Dask worker runs its tasks in a thread of its own, and
#: glibc gives such a thread an arena of 64 MB heaps: every block above that (a chunk's
#: (N, 3072) tables are 100 MB) is then mapped from the kernel and unmapped on free, so
#: its pages fault in again each iteration (a quarter of a worker's time in the kernel
#: at 800², whatever fitter.heap sets). The main arena grows as one heap and keeps what
#: is freed. glibc reads it when the process starts, so the nanny sets it before it
#: spawns the worker (Dask's ``pre-spawn-environ``); workers started by hand need
#: ``MALLOC_ARENA_MAX=1`` in their environment (docs/fitting.md).
ONE_ARENA = {"MALLOC_ARENA_MAX": "1"}


def resolve(task: str):
    """The function named ``task`` ("module:function"), imported in this process."""
    import importlib

    module, name = task.split(":")
    return getattr(importlib.import_module(module), name)


def _task(task: str, chunk):
    """The function named ``task`` (:func:`resolve`; ``fitter.pipeline:_fit_chunk``,
    ``fitter.synthesis_texels:fill_chunk``) on ``chunk``, on a worker: the checkpoint's
    path. By name, so that the worker runs its own import of it. Freed memory is kept
    (:mod:`fitter.heap`; idempotent), set per task rather than per worker so that it
    holds on any cluster's workers, however they were started, and whatever the sending
    process does: Dask's nannies give their workers ``MALLOC_TRIM_THRESHOLD_`` (a local
    cluster's nannies leave it in this process's environment for every later worker too),
    which turns glibc's adaptive mmap threshold off, and such a worker fitted at half the
    speed of a plain process (60 against 125 texels/s, docs/benchmarks.md). BLAS is
    single-threaded inside each chunk function, as in the client's process."""
    heap.keep_freed_memory()
    return resolve(task)(chunk)


def make_client(jobs: int = 1, scheduler: str | None = None, *, timeout: str | None = None):
    """A Dask client: of the scheduler at ``scheduler`` (an existing cluster), or of a new
    ``LocalCluster`` of ``jobs`` worker processes with one thread each.

    Parameters
    ----------
    jobs : int
        Worker processes of the local cluster (ignored with ``scheduler``).
    scheduler : str, optional
        Address of a running scheduler, such as ``tcp://host:8786``.
    timeout : str, optional
        How long to try to reach ``scheduler`` (default :data:`CONNECT_TIMEOUT`).

    Returns
    -------
    distributed.Client
        A client whose ``close`` also closes the local cluster it started.

    Raises
    ------
    SchedulerUnreachable
        No scheduler answered at ``scheduler`` within ``timeout``.
    """
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=timeout or CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as e:     # refused, timed out, bad address
            raise SchedulerUnreachable(
                f"cannot reach the Dask scheduler at {scheduler} ({e}); is `dask scheduler` running "
                "there, and is the address (tcp://HOST:PORT) right?") from e
    else:
        # memory_limit 0: no nanny pausing or killing a worker for its chunk's memory (the
        # chunk size sets it, as with one process); dashboard on a free port, not 8787,
        # so that two runs on one machine do not collide
        import dask

        spawn_env = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **ONE_ARENA}
        with dask.config.set({"distributed.nanny.pre-spawn-environ": spawn_env}):
            cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, memory_limit=0,
                                   dashboard_address=":0", env=_ONE_THREAD)
        client = Client(cluster)
        client._fitter_cluster = cluster      # closed with the client (ChunkEngine.close)
    return client


def close_client(client) -> None:
    """Close ``client`` and the local cluster it may have started (:func:`make_client`)."""
    cluster = getattr(client, "_fitter_cluster", None)
    client.close()
    if cluster is not None:
        cluster.close()


def run_chunks(client, chunks, bar, task: str, *, jobs: int | None = None) -> None:
    """Run the function named ``task`` on ``chunks`` (:class:`fitter.pipeline.ChunkJob`,
    :class:`fitter.synthesis_texels.TexelChunk`: with ``stage``, ``texels`` and
    ``checkpoint``) on the workers of ``client``,
    one task each, and advance ``bar`` as each checkpoint is written. On an error the
    tasks not finished are cancelled and the error is raised here.

    Parameters
    ----------
    client : distributed.Client
        Of :func:`make_client`.
    chunks : list of ChunkJob or TexelChunk
        The chunks without a checkpoint.
    bar : tqdm.tqdm
        Progress over chunks.
    task : str
        "module:function" (:func:`resolve`) that does one chunk and writes its checkpoint.
    jobs : int, optional
        The local cluster's workers, for the message of :class:`WorkerDied`.

    Raises
    ------
    WorkerDied
        A chunk's worker died more often than the scheduler allows.
    """
    from dask.distributed import as_completed
    from distributed.scheduler import KilledWorker

    # a key per submission (the dashboard shows the stage and texel range): a rerun's chunk
    # is a new task even if the cluster still knows an old one of the same range
    run = uuid.uuid4().hex[:8]
    futures = [client.submit(_task, task, c, retries=RETRIES, pure=False,
                             key=f"{c.stage}-{c.texels.start:09d}-{c.texels.stop:09d}-{run}") for c in chunks]
    try:
        # on this client's loop: as_completed defaults to the process's default client,
        # and a future's state awaited on another client's loop fails ("bound to a
        # different event loop") where a process holds two clients (a test's and ours)
        for done in as_completed(futures, loop=client.loop):
            done.result()
            bar.update()
    except KilledWorker as e:
        fewer = f"fewer -j than {jobs} or " if jobs else "more memory per worker or "
        raise WorkerDied(
            f"a worker of the {chunks[0].stage} stage died on every try of a chunk ({e}); out of memory? "
            f"Each worker holds one chunk: rerun with {fewer}a smaller --chunk (the chunks already "
            f"fitted are kept in {chunks[0].checkpoint.parent})") from e
    finally:
        client.cancel([f for f in futures if not f.done()])


class ChunkEngine:
    """Where a stage's chunks run: in this process (``jobs`` 1, no scheduler) or on Dask.
    The Dask client is made at the first stage that has more than one chunk to fit (or
    any, with a scheduler) and kept for the run's other stages; :meth:`close` ends it.

    Parameters
    ----------
    jobs : int
        Worker processes of a local cluster (1: this process).
    scheduler : str, optional
        Address of an existing cluster's scheduler.
    progress : bool
        Print the dashboard's address when the client is made.
    """

    def __init__(self, jobs: int = 1, scheduler: str | None = None, progress: bool = True):
        self.jobs, self.scheduler, self.progress = jobs, scheduler, progress
        self._client = None

    def uses_dask(self, todo: int) -> bool:
        """Whether ``todo`` chunks go to Dask (one chunk is not worth starting a cluster)."""
        return bool(self.scheduler) or (self.jobs > 1 and todo > 1)

    @property
    def client(self):
        """The Dask client, made on first use."""
        if self._client is None:
            self._client = make_client(self.jobs, self.scheduler)
            if self.progress:
                print(f"Dask dashboard: {self._client.dashboard_link}", file=sys.stderr, flush=True)
        return self._client

    def workers(self, todo: int) -> int:
        """Chunks fitted at once, for the progress bar's label; makes the client (and so
        prints the dashboard's address) before the bar starts."""
        if not self.uses_dask(todo):
            return 1
        return min(todo, sum(self.client.nthreads().values()) or 1) if self.scheduler else min(todo, self.jobs)

    def run(self, chunks, bar, task: str) -> None:
        """Do ``chunks`` with the function named ``task`` ("module:function"): here, one
        after the other, or on Dask."""
        if not self.uses_dask(len(chunks)):
            fit_one = resolve(task)
            for c in chunks:
                fit_one(c)
                bar.update()
            return
        run_chunks(self.client, chunks, bar, task, jobs=None if self.scheduler else self.jobs)

    def close(self) -> None:
        """End the Dask client (and the local cluster) if one was made."""
        if self._client is not None:
            close_client(self._client)
            self._client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
