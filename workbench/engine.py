"""Where the frames are processed: in this process, or on a Dask cluster (``--workers``, ``--scheduler``).

``compare``, ``tune`` and ``detect`` cut their work in chunks: runs of consecutive
frames of one session (:class:`Chunk`). An :class:`Engine` runs a function over the
chunks and gives the results back **in chunk order**, whatever order they finish in,
so that what a command reduces and writes is the same as a serial run's, byte for
byte. Three engines:

* serial (neither flag): in this process, one chunk after the other, as before;
* ``--workers N``: a :class:`distributed.LocalCluster` of N single-threaded worker
  processes on 127.0.0.1 (spawned, not forked), OpenCV held to one thread in each;
* ``--scheduler ADDRESS`` (or ``DASK_SCHEDULER_ADDRESS``): an existing cluster, e.g.
  one started with ``dask scheduler`` and ``dask worker``, dask-jobqueue on SLURM or
  dask-kubernetes (docs/scaling.md).

What a frame carries to the next (ransac's Kalman track, ``--temporal`` smoothing)
is a *state* handed from chunk to chunk of one run: :meth:`Engine.map` runs the
stateless half of every chunk (``prepare``: reading, disparity; the bulk of the
cost) in parallel and the stateful half (``finish``: the detectors and the scores)
chained along each run, so that the numbers equal a serial run's exactly. Only
small results come back to the client; the prepared frames stay on the workers.

A worker that dies mid-run has its chunks run again elsewhere by the scheduler
(its lost prepared frames recomputed from their task); a chunk that fails on bad
data stops the run with :class:`ChunkFailedError`, naming the session and frames.
Only the client writes files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from workbench.errors import UsageError, WorkbenchError

#: How long the client waits for a scheduler to answer, and for a first worker to join.
CONNECT_TIMEOUT_S = 10.0
#: Chunks in flight per worker: enough to keep every worker busy while the client reduces, little memory.
IN_FLIGHT_PER_WORKER = 3
#: Chunks per worker at least, where the frames allow: the last chunks then leave no worker idle for long.
CHUNKS_PER_WORKER = 4
#: The environment variable Dask's own tools read for the scheduler's address.
SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"


class EngineKind(str, enum.Enum):
    """Where a run's chunks are processed."""

    SERIAL = "serial"  # in this process
    LOCAL = "local"  # a LocalCluster started for the run (--workers N)
    CLUSTER = "cluster"  # an existing scheduler (--scheduler ADDRESS)


class EngineError(WorkbenchError):
    """The cluster cannot be started or reached, or it lost the run."""

    exit_code = 5


class SchedulerUnreachableError(EngineError):
    """No Dask scheduler answers at the address given."""

    def __init__(self, address: str, problem: str) -> None:
        self.address = address
        super().__init__(
            f"cannot reach the Dask scheduler at {address} ({problem}); start one with `dask scheduler` and "
            f"`dask worker {address}`, or pass --workers N for a cluster on this machine"
        )


class ChunkFailedError(EngineError):
    """A chunk of frames failed; the message names its session and frames and what went wrong."""

    def __init__(self, chunk: str, problem: str, *, exit_code: int | None = None) -> None:
        self.chunk = chunk
        self.problem = problem
        if exit_code is not None:
            self.exit_code = exit_code
        super().__init__(f"{chunk}: {problem}; the run stopped and nothing was written")

    def __reduce__(self):  # raised in a worker, unpickled in the client
        return (_chunk_failed, (self.chunk, self.problem, self.exit_code))


def _chunk_failed(chunk: str, problem: str, exit_code: int) -> ChunkFailedError:
    return ChunkFailedError(chunk, problem, exit_code=exit_code)


# --------------------------------------------------------------------------
# Chunks
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Chunk:
    """A run of frames of one session, processed by one call.

    Attributes
    ----------
    session : str
        The session's location (a path every worker sees, or an fsspec URL).
    session_position : int
        Its position on the command line.
    frames : tuple of int
        Frame indices, increasing.
    run : int
        The run of consecutive frames it belongs to, counted over the whole command: chunks of one run
        pass their state (:meth:`Engine.map`) from one to the next, in order.
    payload : object
        What the command sends along (e.g. the ground truth's PNG bytes of each frame).
    """

    session: str
    session_position: int
    frames: tuple[int, ...]
    run: int = 0
    payload: Any = None

    def describe(self) -> str:
        """``session walk.mcap, frames 10 to 13`` (for messages)."""
        first, last = self.frames[0], self.frames[-1]
        frames = f"frame {first}" if first == last else f"frames {first} to {last}"
        return f"session {self.session}, {frames}"


def cut_chunks(
    session: str, session_position: int, frames: Sequence[int], *, size: int, run_start: int = 0,
    payload: Callable[[tuple[int, ...]], Any] | None = None,
) -> list[Chunk]:
    """`frames` of one session cut into runs of consecutive indices, and each run into chunks of at most `size`.

    Parameters
    ----------
    session, session_position
        As :class:`Chunk`'s.
    frames : sequence of int
        The frames to process (any order, no repeats).
    size : int
        Most frames per chunk, >= 1.
    run_start : int
        The run number of this session's first run (runs are numbered over the command).
    payload : callable, optional
        Frame indices of a chunk -> its :attr:`Chunk.payload`.

    Returns
    -------
    list of Chunk
        In frame order; a chunk never spans a gap, so a state carried along a run is never carried over one.
    """
    if size < 1:
        raise UsageError("size", "at least 1 frame per chunk", size)
    ordered = sorted(int(i) for i in frames)
    chunks, run = [], run_start
    for position, index in enumerate(ordered):
        new_run = position > 0 and index != ordered[position - 1] + 1
        run += new_run
        if position == 0 or new_run or len(chunks[-1][1]) >= size:
            chunks.append((run, []))
        chunks[-1][1].append(index)
    return [
        Chunk(session, session_position, tuple(f), run, None if payload is None else payload(tuple(f)))
        for run, f in chunks
    ]


def chunk_size(total_frames: int, workers: int, *, most: int) -> int:
    """Frames per chunk: at most `most`, fewer when there are few frames, so that the workers share them evenly.

    ``max(1, min(most, total_frames // (CHUNKS_PER_WORKER * workers)))``; in this process `most`.
    """
    if workers <= 1:
        return most
    return max(1, min(most, total_frames // (CHUNKS_PER_WORKER * workers)))


# --------------------------------------------------------------------------
# The engine
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class EngineChoice:
    """What the command line asked for: ``--workers N``, ``--scheduler ADDRESS``, or neither (serial)."""

    workers: int | None = None
    scheduler: str | None = None

    def __post_init__(self) -> None:
        if self.workers is not None and self.scheduler is not None:
            raise UsageError("--workers", f"either --workers or --scheduler (or {SCHEDULER_ENV}), not both",
                             f"--workers {self.workers} --scheduler {self.scheduler}")
        if self.workers is not None and not (isinstance(self.workers, int) and self.workers >= 1):
            raise UsageError("--workers", "a number of worker processes >= 1", self.workers)
        if self.scheduler is not None and not self.scheduler.strip():
            raise UsageError("--scheduler", "a scheduler address such as tcp://10.0.0.5:8786", self.scheduler)

    @property
    def kind(self) -> EngineKind:
        if self.scheduler is not None:
            return EngineKind.CLUSTER
        return EngineKind.SERIAL if self.workers is None else EngineKind.LOCAL


@dataclass
class RunRecord:
    """The run's own facts, for the JSON's ``run`` record (never part of the metrics)."""

    engine: str
    workers: int
    scheduler: str | None
    chunks: int = 0
    bytes_to_client: int = 0
    start_s: float = 0.0  # starting or reaching the cluster
    wall_time_s: float = 0.0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


class Engine:
    """Runs chunks in this process or on a Dask cluster; a context manager (closes what it started).

    Use :func:`open_engine`. Attributes: :attr:`kind`, :attr:`workers` (the cluster's worker count, 1
    serial), :attr:`dashboard_link` (None without a dashboard), :attr:`record` (a :class:`RunRecord`).
    """

    def __init__(self, kind: EngineKind, *, client=None, cluster=None, address: str | None = None) -> None:
        self.kind = kind
        self._client = client
        self._cluster = cluster
        self.workers = 1 if client is None else max(1, len(client.scheduler_info()["workers"]))
        self.dashboard_link = None if client is None else _dashboard_link(client)
        self.record = RunRecord(engine=kind.value, workers=self.workers, scheduler=address)
        self._began = time.perf_counter()

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc_info) -> bool:
        self.close()
        return False

    def close(self) -> None:
        """Close the client and a cluster started for the run."""
        self.record.wall_time_s = round(time.perf_counter() - self._began, 3)
        with contextlib.suppress(Exception):  # closing never hides the run's own outcome
            if self._client is not None:
                self._client.close()
            if self._cluster is not None:
                self._cluster.close()
        self._client = self._cluster = None

    def map(
        self,
        chunks: Sequence[Chunk],
        prepare: Callable[[Chunk], Any],
        finish: Callable[[Chunk, Any, Any], tuple[Any, Any]],
        *,
        chained: bool,
        on_done: Callable[[Chunk], None] | None = None,
        size_of: Callable[[Any], int] | None = None,
    ) -> Iterator[Any]:
        """``finish(chunk, prepare(chunk), state)[0]`` of every chunk, yielded in chunk order.

        Parameters
        ----------
        chunks : sequence of Chunk
            In the order results are wanted; the chunks of one run in frame order.
        prepare : callable
            Chunk -> what its frames become before anything carried is needed (no state).
        finish : callable
            ``(chunk, prepared, state) -> (result, state after)``; `state` is None for a run's first
            chunk, else what the previous chunk of the run returned (with `chained`).
        chained : bool
            Pass the state along each run; False: every chunk starts from None (nothing carried).
        on_done : callable, optional
            Called in this thread with each chunk whose result is ready, in the order they finish
            (a progress bar).
        size_of : callable, optional
            Result -> its bytes, added up in :attr:`record` ``bytes_to_client``.

        Raises
        ------
        ChunkFailedError
            A chunk raised, or the cluster lost it too often (its workers died); the other chunks are
            cancelled.
        """
        self.record.chunks += len(chunks)
        if self._client is None:
            results = _serial(chunks, prepare, finish, chained=chained, on_done=on_done)
        else:
            window = IN_FLIGHT_PER_WORKER * self.workers
            results = _on_cluster(self._client, chunks, prepare, finish, chained=chained, on_done=on_done,
                                  window=window)
        for result in results:
            if size_of is not None:
                self.record.bytes_to_client += size_of(result)
            yield result

    def keep(self, chunks: Sequence[Chunk], prepare: Callable[[Chunk], Any], *,
             on_done: Callable[[Chunk], None] | None = None) -> list:
        """``prepare(chunk)`` of every chunk, in chunk order, kept where it was computed.

        Serial: the results themselves. On a cluster: a future of each, held on its worker, every one
        finished (or :class:`ChunkFailedError`, the others cancelled). Use :meth:`each` to run a function
        beside each part; the parts stay on the workers (e.g. tune's prepared frames).
        """
        if self._client is None:
            return list(self.map(chunks, prepare, _as_is, chained=False, on_done=on_done))
        self.record.chunks += len(chunks)
        futures = [self._client.submit(_kept, chunk, prepare, key=_task_key("kept", chunk), pure=False)
                   for chunk in chunks]
        _await_all(self._client, futures, chunks, on_done=on_done)
        return futures

    def each(self, chunks: Sequence[Chunk], parts: Sequence, function: Callable, *args) -> list:
        """``function(chunk, part, *args)`` of every chunk and its part from :meth:`keep`, results in chunk order.

        On a cluster each runs where its part is held, and only the results travel; an error raises
        :class:`ChunkFailedError` naming the chunk, the others cancelled.
        """
        if self._client is None:
            return [run_chunk(chunk, functools.partial(_beside, function, part, args), _as_is, None)[0]
                    for chunk, part in zip(chunks, parts)]
        futures = [self._client.submit(_on_part, function, chunk, part, args, key=_task_key("each", chunk), pure=False)
                   for chunk, part in zip(chunks, parts)]
        _await_all(self._client, futures, chunks)
        return self._client.gather(futures)


def open_engine(choice: EngineChoice, *, echo: Callable[[str], None] | None = None) -> Engine:
    """The engine `choice` asks for, started or connected; `echo` is told the dashboard's link.

    Raises
    ------
    SchedulerUnreachableError
        ``--scheduler`` names an address where no scheduler answers within :data:`CONNECT_TIMEOUT_S`.
    EngineError
        The scheduler has no worker within that time, or a local cluster cannot start.
    """
    import cv2  # noqa: F401 - loads OpenCV's BLAS, so that it is held below

    began = time.perf_counter()
    hold_blas_threads()  # the client computes too (a serial run): the same numbers as the workers'
    if choice.kind is EngineKind.SERIAL:
        return Engine(EngineKind.SERIAL)
    client, cluster = (_connect(choice.scheduler) if choice.kind is EngineKind.CLUSTER
                       else _local_cluster(choice.workers))
    try:
        _prepare_workers(client)
        engine = Engine(choice.kind, client=client, cluster=cluster,
                        address=choice.scheduler if cluster is None else cluster.scheduler_address)
        engine.record.start_s = round(time.perf_counter() - began, 3)
    except BaseException:
        client.close()
        if cluster is not None:
            cluster.close()
        raise
    if echo is not None and engine.dashboard_link is not None:
        echo(f"Dask dashboard: {engine.dashboard_link} ({engine.workers} worker(s))")
    return engine


def _connect(address: str):
    """A client of the scheduler at `address`, with at least one worker."""
    from distributed import Client

    try:
        client = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as error:
        raise SchedulerUnreachableError(address, _short_problem(error)) from None
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
    except (TimeoutError, OSError):
        client.close()
        raise EngineError(
            f"the Dask scheduler at {address} has no worker (waited {CONNECT_TIMEOUT_S:.0f} s); start one with "
            f"`dask worker {address} --nthreads 1`"
        ) from None
    return client, None


def _local_cluster(workers: int):
    """A LocalCluster of `workers` single-threaded processes on 127.0.0.1, and its client."""
    from distributed import Client, LocalCluster

    import dask

    # Dask starts workers with MALLOC_TRIM_THRESHOLD_=65536, which turns off glibc's adaptive mmap threshold:
    # every large NumPy temporary is then mapped and unmapped afresh, and the detectors ran 2-5x slower there.
    environ = {key: value for key, value in dask.config.get("distributed.nanny.pre-spawn-environ", {}).items()
               if key != "MALLOC_TRIM_THRESHOLD_"}
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ": environ, **_WORKER_CONFIG}):
            cluster = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address="127.0.0.1:0", silence_logs=logging.CRITICAL, worker_dashboard_address=None,
            )
    except Exception as error:  # noqa: BLE001 - whatever stops the processes, said in one line
        raise EngineError(f"--workers {workers}: the local Dask cluster did not start ({_short_problem(error)})") from None
    return Client(cluster, set_as_default=False), cluster


#: The workers' statistical profiler samples every thread's stack each 10 ms, under the GIL: off (the
#: dashboard's other pages stay).
_WORKER_CONFIG = {"distributed.worker.profile.enabled": False}


class _OneOpenCVThread:
    """A worker plugin: OpenCV and its BLAS held to one thread, the worker's tasks being the parallelism."""

    name = "workbench-opencv-threads"

    def setup(self, worker) -> None:
        import cv2

        cv2.setNumThreads(1)
        hold_blas_threads()
        _large_allocations_kept()


def _large_allocations_kept() -> None:
    """On a worker started with MALLOC_TRIM_THRESHOLD_ set (Dask's nanny sets 65536), keep large blocks.

    Setting that variable turns off glibc's adaptive thresholds, so each large NumPy temporary is
    mapped and unmapped anew (2-5x slower detectors); the values below are glibc's own adaptive
    ceilings (32 MiB mmap threshold, twice that for trimming). glibc on Linux only; elsewhere nothing.
    """
    import ctypes
    import ctypes.util

    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    mallopt(m_mmap_threshold, 32 * 1024 * 1024)
    mallopt(m_trim_threshold, 64 * 1024 * 1024)


def hold_blas_threads() -> int:
    """Hold every OpenBLAS loaded in this process (OpenCV's, numpy's) to one thread; returns how many were held.

    A threaded BLAS splits a product differently with another thread count, and its last bits change
    (cv2.gemm in the fuzzy detector's window fits): held to one thread in the client and in every
    worker, a run gives the same numbers on any machine and any cluster. It costs nothing here: the
    products are small, and the workers are the parallelism. Linux (``/proc/self/maps``); elsewhere
    a no-op that returns 0.
    """
    import ctypes

    held = 0
    for path in _loaded_libraries("openblas"):
        try:
            library = ctypes.CDLL(path)
        except OSError:
            continue
        for symbol in ("openblas_set_num_threads", "openblas_set_num_threads64_", "scipy_openblas_set_num_threads64_"):
            setter = getattr(library, symbol, None)
            if setter is not None:
                setter(ctypes.c_int(1))
                held += 1
                break
    return held


def _loaded_libraries(name: str) -> list[str]:
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as maps:
            paths = {line.split()[-1] for line in maps if "/" in line and name in line.rsplit("/", 1)[-1]}
    except OSError:
        return []
    return sorted(p for p in paths if ".so" in p)


def _prepare_workers(client) -> None:
    from distributed.diagnostics.plugin import WorkerPlugin

    plugin = type("OneOpenCVThread", (_OneOpenCVThread, WorkerPlugin), {})()
    client.register_plugin(plugin, name=_OneOpenCVThread.name)


def _dashboard_link(client) -> str | None:
    """The scheduler's dashboard, when it serves one (bokeh installed there)."""
    try:
        services = client.scheduler_info().get("services", {})
    except Exception:  # noqa: BLE001 - a link is a courtesy
        return None
    return client.dashboard_link if "dashboard" in services else None


def _short_problem(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return (text[0] if text else type(error).__name__)[:200]


# --------------------------------------------------------------------------
# Running chunks
# --------------------------------------------------------------------------


def _serial(chunks, prepare, finish, *, chained: bool, on_done) -> Iterator[Any]:
    states: dict[int, Any] = {}
    for chunk in chunks:
        result, state = run_chunk(chunk, prepare, finish, states.get(chunk.run) if chained else None)
        if chained:
            states[chunk.run] = state
        if on_done is not None:
            on_done(chunk)
        yield result


def run_chunk(chunk: Chunk, prepare, finish, state) -> tuple[Any, Any]:
    """`prepare` then `finish` of one chunk; an error becomes :class:`ChunkFailedError` naming the chunk."""
    return _finish(chunk, _prepare(chunk, prepare), state, finish)


def _prepare(chunk: Chunk, prepare):
    try:
        return prepare(chunk)
    except ChunkFailedError:
        raise
    except Exception as error:  # noqa: BLE001 - any failure of a chunk is named with its frames
        raise _failure(chunk, error) from None


def _finish(chunk: Chunk, prepared, state, finish):
    try:
        return finish(chunk, prepared, state)
    except ChunkFailedError:
        raise
    except Exception as error:  # noqa: BLE001
        raise _failure(chunk, error) from None


def _failure(chunk: Chunk, error: BaseException) -> ChunkFailedError:
    from workbench.errors import exit_code_for, message_for

    code = exit_code_for(error)
    problem = message_for(error) if code is not None else f"{type(error).__name__}: {error}"
    return ChunkFailedError(chunk.describe(), problem, exit_code=code if code is not None else 1)


def _whole(chunk: Chunk, prepare, finish):
    return _finish(chunk, _prepare(chunk, prepare), None, finish)[0]


def _first(pair):
    return pair[0]


def _second(pair):
    return pair[1]


def _on_cluster(client, chunks, prepare, finish, *, chained: bool, on_done, window: int) -> Iterator[Any]:
    """Submit the chunks (at most `window` ahead of the one awaited), yield their results in order."""
    from distributed import as_completed

    finishing = None  # as_completed over the submitted result futures (made with the first)
    futures: list = []  # each chunk's result future, in chunk order (None once yielded)
    states: dict[int, Any] = {}  # the future of each run's latest state
    pending: dict = {}  # unfinished result future -> its chunk
    try:
        for head, chunk in enumerate(chunks):
            while len(futures) < len(chunks) and len(futures) - head < window:
                ahead = chunks[len(futures)]
                future = _submit(client, ahead, prepare, finish, chained=chained, states=states)
                futures.append(future)
                pending[future] = ahead
                if finishing is None:
                    finishing = as_completed([future], loop=client.loop)
                else:
                    finishing.add(future)
            future = futures[head]
            while future in pending:
                finished = next(finishing)
                done_chunk = pending.pop(finished)
                _raise_if_failed(finished, done_chunk)
                if on_done is not None:
                    on_done(done_chunk)
            futures[head] = None
            yield future.result()
    finally:
        if pending:  # an error, or the caller stopped early: nothing more is computed
            client.cancel(list(pending), force=True)


def _submit(client, chunk: Chunk, prepare, finish, *, chained: bool, states: dict):
    if not chained:
        return client.submit(_whole, chunk, prepare, finish, key=_task_key("chunk", chunk), pure=False)
    prepared = client.submit(_prepare, chunk, prepare, key=_task_key("prepare", chunk), pure=False)
    pair = client.submit(_finish, chunk, prepared, states.get(chunk.run), finish, key=_task_key("finish", chunk),
                         pure=False)
    states[chunk.run] = client.submit(_second, pair, key=_task_key("state", chunk), pure=False)
    return client.submit(_first, pair, key=_task_key("result", chunk), pure=False)


def _as_is(chunk: Chunk, prepared, state):
    return prepared, None


def _kept(chunk: Chunk, prepare):
    return run_chunk(chunk, prepare, _as_is, None)[0]


def _beside(function: Callable, part, args: tuple, chunk: Chunk):
    return function(chunk, part, *args)


def _on_part(function: Callable, chunk: Chunk, part, args: tuple):
    return run_chunk(chunk, functools.partial(_beside, function, part, args), _as_is, None)[0]


def _task_key(prefix: str, chunk: Chunk) -> str:
    return f"{prefix}-{chunk.session_position}-{chunk.frames[0]}-{chunk.frames[-1]}-{_token()}"


def _token() -> str:
    return os.urandom(6).hex()


def _await_all(client, futures: list, chunks: Sequence[Chunk], *, on_done=None) -> None:
    """Wait for every future (one per chunk, in order), telling `on_done` of each as it finishes.

    The first failure raises :class:`ChunkFailedError` naming its chunk, and the others are cancelled.
    """
    from distributed import as_completed

    of = dict(zip((f.key for f in futures), chunks))
    try:
        for future in as_completed(futures, loop=client.loop):
            _raise_if_failed(future, of[future.key])
            if on_done is not None:
                on_done(of[future.key])
    except BaseException:
        client.cancel(futures, force=True)
        raise


def _raise_if_failed(future, chunk: Chunk) -> None:
    if future.status != "error":
        return
    error = future.exception()
    if isinstance(error, ChunkFailedError):
        raise error
    # the scheduler gave up on the chunk: its workers died (KilledWorker), or a result could not travel
    raise ChunkFailedError(chunk.describe(), f"the cluster lost it ({_short_problem(error)})")


# --------------------------------------------------------------------------
# What a worker process keeps between chunks
# --------------------------------------------------------------------------

#: Entries a process keeps (:func:`worker_cached`): the chunks of a session come together, so a few suffice.
WORKER_CACHE_ENTRIES = 2
_WORKER_CACHE: dict = {}


def worker_cached(key: tuple, build: Callable[[], Any], *, source=None) -> Any:
    """``build()`` once per `key` in this process, kept for the chunks that follow (the last few keys).

    A worker's chunks of one session share its reader (whose chunk index is then read once, which over
    a URL saves two requests per MCAP chunk and chunk of work) and its pipeline (the rectification maps).
    `key` must name everything `build` depends on, e.g. ``("compare", session, repr(settings))``; the
    identity of the file `source` (size and modification time; a URL's size) joins it, so that a session
    rewritten under the same name is read afresh.
    """
    if source is not None:
        key = (*key, _identity(source))
    if key not in _WORKER_CACHE:
        while len(_WORKER_CACHE) >= WORKER_CACHE_ENTRIES:
            _WORKER_CACHE.pop(next(iter(_WORKER_CACHE)))
        _WORKER_CACHE[key] = build()
    return _WORKER_CACHE[key]


def _identity(source) -> tuple:
    from workbench.store import locations

    if locations.is_url(source):
        return (locations.input_size(source),)
    try:
        stat = os.stat(source)
    except OSError:
        return ()
    return stat.st_size, stat.st_mtime_ns, stat.st_ino


# --------------------------------------------------------------------------
# What travels: masks as PNG bytes
# --------------------------------------------------------------------------


def png_bytes(mask) -> bytes:
    """A (H, W) uint8 mask (labels, classes) as lossless PNG bytes, to travel between a worker and the client.

    Masks have few values in large regions, so PNG's filters and deflate make them a few kB; level 1
    costs little time.
    """
    import cv2
    import numpy as np

    mask = np.ascontiguousarray(mask, dtype=np.uint8)
    done, buffer = cv2.imencode(".png", mask, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not done:
        raise ValueError(f"OpenCV could not PNG-encode a mask of shape {mask.shape}")
    return buffer.tobytes()


def png_array(data: bytes, *, shape: tuple[int, int]):
    """:func:`png_bytes` back to the (H, W) uint8 mask; `shape` is checked before the pixels are decoded."""
    import cv2
    import numpy as np

    # the IHDR chunk gives the size: a PNG of another size is refused before anything is inflated
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n":
        raise EngineError("a mask sent by a worker is not a PNG")
    cols, rows = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if (rows, cols) != tuple(shape):
        raise EngineError(f"a mask sent by a worker is {cols}x{rows}; expected {shape[1]}x{shape[0]}")
    mask = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if mask is None or mask.dtype != np.uint8 or mask.shape != tuple(shape):
        raise EngineError("a mask sent by a worker cannot be decoded")
    return mask
