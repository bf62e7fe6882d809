"""The front-end's worker processes: :meth:`DualModeFrontend.detect` of a log's frames, ahead of
the loop that consumes them.

``detect`` (decoding, range-Doppler, CFAR, angles, fusion) depends on a frame's cubes and the
configuration only, so it runs in other processes, in any order; the caller keeps the stateful
half (``classify``: ego-velocity with the EKF's hint, mover memory) and runs it in frame order,
so the scans are those of the inline front-end bit for bit.

Where a worker's cubes come from (:class:`Task` ``cubes``):

- a log with a cube store (:meth:`radarslam.types.Log.cube_storage`, a native log and wrappers
  that keep its cubes) is iterated without cubes; the loop reads each frame's cubes as stored
  (int16 I/Q, the CRC checked) into memory it shares with the workers (an anonymous memfd, one
  slot per frame in flight, :class:`CubesInSlot`), and a worker decodes them: 1.6 ms a frame in
  the loop instead of 2-4 ms in the worker, and no 2 MB through a pipe. Where that memory is not
  available (not Linux, or :data:`SHARE_CUBES` off) the workers read the cubes from the store
  themselves (:class:`CubesInStore`);
- any other log's cubes go through the pipe (:class:`PipedCubes`).

The messages are dataclasses, one meaning each: loop -> worker :class:`Setup` (once, first)
then :class:`Task`; worker -> loop :class:`Done`, :class:`Failed` (a frame) or
:class:`SetupFailed`. The process plumbing (start, pipes, reaping) is :mod:`radarslam.workers`.
"""

from __future__ import annotations

import logging
import os
import pickle
import time
from collections import deque
from dataclasses import dataclass
from typing import Generator, Iterator

import numpy as np

from radarslam.errors import RadarSlamError
from radarslam.types import CubeStore, Frame, Log, cube_storage_of
from radarslam.workers import exit_code, start_worker, stop_workers, worker_code

log = logging.getLogger(__name__)

#: a cube store's cubes are read by the loop into memory shared with the workers (else by the
#: workers themselves, from their copy of the store)
SHARE_CUBES = True

#: the exceptions the consumer records as the run's error (it keeps what it computed): raised at
#: the turn of the frame they belong to, after the frames before it
LOOP_ERRORS = (RadarSlamError, ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError, OSError)

#: extra slots beyond the frames in flight: the one being handed out and the one being read
_SPARE_SLOTS = 2

#: slot offsets are multiples of this (bytes): every dtype a cube is stored in stays aligned
_SLOT_ALIGN = 64

_WORKER_CODE = worker_code("radarslam.frontend.workers")


class _SlotLayout:
    """Where frame slot k's stored cubes lie in the memory shared with the workers."""

    def __init__(self, n: int, layout: dict[str, tuple[tuple[int, ...], np.dtype]]):
        self.n, self.layout = int(n), dict(layout)
        self.offsets: dict[str, int] = {}
        off = 0
        for m, (shape, dtype) in self.layout.items():
            self.offsets[m] = off
            nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
            off += -(-nbytes // _SLOT_ALIGN) * _SLOT_ALIGN
        self.slot_bytes = off
        self.total_bytes = self.n * self.slot_bytes

    def views(self, memory, slot: int) -> dict[str, np.ndarray]:
        """{mode: array in ``slot`` of ``memory``, of the stored shape and dtype}."""
        base = slot * self.slot_bytes
        return {
            m: np.frombuffer(memory, dtype=dtype, count=int(np.prod(shape)), offset=base + self.offsets[m]).reshape(
                shape
            )
            for m, (shape, dtype) in self.layout.items()
        }


# ---- messages ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class SharedSlots:
    """The memory shared with the loop: a descriptor the worker inherited (same number), its
    size in bytes, and the slot layout."""

    fd: int
    n_bytes: int
    layout: _SlotLayout


@dataclass(frozen=True)
class Setup:
    """Loop -> worker, once, first: the front-end, the store a worker reads cubes from
    (:class:`CubesInStore`; else None), the shared memory (:class:`CubesInSlot`; else None)."""

    frontend: object  # DualModeFrontend
    store: CubeStore | None
    shared: SharedSlots | None


@dataclass(frozen=True)
class PipedCubes:
    """The frame's cubes, in the message."""

    cubes: dict[str, np.ndarray]

    def load(self, worker: "_WorkerState", position: int) -> tuple[dict[str, np.ndarray], float]:
        return self.cubes, 0.0


@dataclass(frozen=True)
class CubesInSlot:
    """The frame's cubes as stored, in ``slot`` of the shared memory; ``scales``: {mode: int16
    scale, or None for a cube stored as complex64}."""

    slot: int
    scales: dict[str, float | None]

    def load(self, worker: "_WorkerState", position: int) -> tuple[dict[str, np.ndarray], float]:
        from radarslam.datasets.native import decode_cube_int16

        c0 = time.process_time()
        views = worker.slots.views(worker.memory, self.slot)
        cubes = {
            m: views[m] if scale is None else decode_cube_int16(views[m], scale, out=worker.buffer(m, views[m].shape))
            for m, scale in self.scales.items()
        }
        return cubes, time.process_time() - c0


@dataclass(frozen=True)
class CubesInStore:
    """The worker reads the frame's cubes from its copy of the store, by position."""

    def load(self, worker: "_WorkerState", position: int) -> tuple[dict[str, np.ndarray], float]:
        c0 = time.process_time()
        cubes = worker.store.read_cubes(position, reuse_buffers=True)  # detect is done with them before the next
        return cubes, time.process_time() - c0


@dataclass(frozen=True)
class Task:
    """Loop -> worker: detect the frame at ``position`` (log frame ``index``, for messages)."""

    position: int
    index: int
    cubes: PipedCubes | CubesInSlot | CubesInStore


@dataclass(frozen=True)
class Done:
    """Worker -> loop: the frame's detections, the worker's CPU seconds on it, of which reading."""

    position: int
    detections: object  # FrameDetections
    cpu_s: float
    read_cpu_s: float


@dataclass(frozen=True)
class Failed:
    """Worker -> loop: the frame at ``position`` failed."""

    position: int
    exc_type: str
    message: str
    traceback: str


@dataclass(frozen=True)
class SetupFailed:
    """Worker -> loop: the worker could not set up (it exits)."""

    exc_type: str
    message: str
    traceback: str


# ---- the loop's side ---------------------------------------------------------------------------
class FrontendWorkers:
    """Worker processes running ``DualModeFrontend.detect``; frame position q goes to worker
    q % n, each serves its frames in order.

    A worker is a plain ``python -c`` subprocess (like the simulator's prefetch workers), not a
    multiprocessing spawn / forkserver child: those re-import the caller's main script (a
    script without a ``__main__`` guard would run again in every worker), and fork is unsafe
    once gtsam's and OpenBLAS's threads run. It exits when its stdin closes, so the end of the
    run, an error, Ctrl-C or the death of this process stop it.
    """

    def __init__(self, n: int, name: str, shared_bytes: int = 0):
        """``shared_bytes`` > 0: a memory area of that size shared with the workers (an
        anonymous memfd passed to them; Linux), :attr:`memory`, else None."""
        self.n, self.name = int(n), name
        self.procs: list = []
        self.memory = None
        self._shared_fd: int | None = None
        self._shared_bytes = int(shared_bytes)
        self.t_start = time.perf_counter()
        fd = None
        try:
            if shared_bytes > 0 and hasattr(os, "memfd_create"):
                import mmap

                fd = os.memfd_create("radarslam-frontend-cubes")
                os.ftruncate(fd, shared_bytes)
                self.memory = mmap.mmap(fd, shared_bytes)
            for _ in range(self.n):
                self.procs.append(start_worker(_WORKER_CODE, () if fd is None else (fd,)))
            self._shared_fd = fd  # the same descriptor number in each worker
        except BaseException:
            self.close()
            raise
        finally:
            if fd is not None:
                os.close(fd)  # the mapping stays

    def setup(self, frontend, store: CubeStore | None, layout: _SlotLayout | None) -> None:
        """Send every worker its :class:`Setup` (``layout`` only with :attr:`memory`)."""
        shared = None
        if layout is not None and self.memory is not None:
            shared = SharedSlots(self._shared_fd, self._shared_bytes, layout)
        for k in range(self.n):
            self._send(k, Setup(frontend, store, shared))

    def submit(self, task: Task) -> None:
        self._send(task.position % self.n, task)

    def _send(self, k: int, msg) -> None:
        proc = self.procs[k][0]
        try:
            pickle.dump(msg, proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            proc.stdin.flush()
        except OSError:
            pass  # the worker is gone: reading its next result says so, naming the frame

    def result(self, q: int, index: int) -> Done:
        """The :class:`Done` of frame position q (log frame ``index``, for messages)."""
        proc, rfile = self.procs[q % self.n]
        while True:
            try:
                item = pickle.load(rfile)
            except (EOFError, OSError, pickle.UnpicklingError):
                raise RadarSlamError(
                    f"{self.name}, frame {index}: the front-end worker process died (exit code {exit_code(proc)})"
                ) from None
            if isinstance(item, SetupFailed):
                log.debug("front-end worker traceback:\n%s", item.traceback)
                raise RadarSlamError(
                    f"{self.name}, frame {index}: the front-end worker could not start: {item.exc_type}: {item.message}"
                )
            if item.position != q:
                continue  # a result of a frame the loop never asked for (it moved on): dropped
            if isinstance(item, Failed):
                log.debug("front-end worker traceback:\n%s", item.traceback)
                raise RadarSlamError(
                    f"{self.name}, frame {index}: the front-end worker failed: {item.exc_type}: {item.message}"
                )
            return item

    def close(self) -> None:
        """Close every worker's pipes (each exits at EOF of its stdin), then reap them."""
        procs, self.procs = self.procs, []
        stop_workers(procs)
        memory, self.memory = self.memory, None
        if memory is not None:
            try:
                memory.close()
            except BufferError:  # a view of it still exists: the mapping goes with the last one
                pass


class PrefetchedDetections:
    """A log's frames with their :meth:`DualModeFrontend.detect` computed in worker processes,
    up to ``ahead`` frames before the loop.

    Take the frames through :meth:`frames` and, for each frame it yields, its detections through
    :meth:`detections`. Timers (added to ``timers``, seconds): ``frontend_wait`` the loop waiting
    for the workers' results, ``frontend_workers_cpu`` the workers' CPU time (cube reading and
    decoding included), ``frontend_workers_read_cpu`` their reading and decoding alone,
    ``frontend_loop_read`` the loop reading stored cubes for the workers.
    """

    def __init__(self, frontend, n_workers: int, ahead: int, timers: dict[str, float]):
        self.frontend, self.n_workers, self.ahead = frontend, int(n_workers), int(ahead)
        self.timers = timers
        for key in ("frontend_wait", "frontend_workers_cpu", "frontend_workers_read_cpu", "frontend_loop_read"):
            timers.setdefault(key, 0.0)
        self._pool: FrontendWorkers | None = None
        self._handed: tuple[int, Frame, BaseException | None] | None = None  # the frame last yielded

    def frames(self, log_obj: Log, limit: int | None = None) -> Generator[Frame, None, None]:
        """The log's frames (at most ``limit``); close the iterator (or exhaust it) to stop the
        workers. An error reading a frame is raised after the frames before it."""
        name = str(log_obj.path or "log")
        storage = cube_storage_of(log_obj)
        store = storage.store if storage is not None else None
        # a stored log is iterated without its cubes: 2 MB of int16 a frame need not be read,
        # decoded and pickled through a pipe here
        source = storage.frames_without_cubes if store is not None else log_obj
        layout = None
        if store is not None and SHARE_CUBES:
            layout = _SlotLayout(self.ahead + _SPARE_SLOTS, store.stored_layout())
        t0 = time.perf_counter()
        pool = self._pool = FrontendWorkers(self.n_workers, name, layout.total_bytes if layout is not None else 0)
        try:
            if pool.memory is None:
                layout = None
            pool.setup(self.frontend, store if layout is None else None, layout)  # built while the workers import
            log.debug(
                "%s: front-end in %d worker process(es), %d frames ahead (%s; started in %.2f s)",
                name,
                pool.n,
                self.ahead,
                "cubes sent" if store is None else ("loop reads the cubes" if layout else "they read the cubes"),
                time.perf_counter() - t0,
            )
            yield from self._ahead(iter(source), limit, store, layout)
        finally:
            self.close()

    def _ahead(self, it: Iterator[Frame], limit: int | None, store, layout) -> Iterator[Frame]:
        ahead: deque = deque()
        read_error: BaseException | None = None
        q = 0
        while limit is None or q < limit:
            try:
                frame = next(it)
            except StopIteration:
                break
            except LOOP_ERRORS as exc:  # the frames before it are still handed out first
                read_error = exc
                break
            ahead.append((q, frame, self._submit(q, frame, store, layout)))
            q += 1
            if len(ahead) > self.ahead:
                self._handed = ahead.popleft()
                yield self._handed[1]
        while ahead:
            self._handed = ahead.popleft()
            yield self._handed[1]
        if read_error is not None:
            raise read_error

    def _submit(self, q: int, frame: Frame, store, layout) -> BaseException | None:
        """Hand frame position q to its worker; the problem to raise at its turn, or None."""
        if store is None:
            if frame.cubes is None:
                return RadarSlamError(f"frame {frame.index}: frontend.source 'cubes' but the frame has no cubes")
            self._pool.submit(Task(q, frame.index, PipedCubes(frame.cubes)))
            return None
        if layout is None:
            self._pool.submit(Task(q, frame.index, CubesInStore()))
            return None
        t_read = time.perf_counter()
        try:
            # a slot is written again only after its frame's result came back
            slot = q % layout.n
            stored = store.read_stored_cubes(q, into=layout.views(self._pool.memory, slot))
            self._pool.submit(Task(q, frame.index, CubesInSlot(slot, {m: sc for m, (_, sc) in stored.items()})))
            return None
        except LOOP_ERRORS as exc:  # raised at this frame's turn, like a worker's
            return exc
        finally:
            self.timers["frontend_loop_read"] += time.perf_counter() - t_read

    def detections(self, frame: Frame):
        """The ``FrameDetections`` of ``frame`` when it is the frame :meth:`frames` yielded last,
        else None (the caller runs ``detect`` itself)."""
        if self._handed is None or frame is not self._handed[1]:
            return None
        q, _, problem = self._handed
        if problem is not None:
            raise problem
        t0 = time.perf_counter()
        done = self._pool.result(q, frame.index)
        self.timers["frontend_wait"] += time.perf_counter() - t0
        if q == 0:
            t_first = time.perf_counter() - self._pool.t_start
            log.debug("first front-end result %.2f s after the workers' start", t_first)
        self.timers["frontend_workers_cpu"] += done.cpu_s
        self.timers["frontend_workers_read_cpu"] += done.read_cpu_s
        return done.detections

    def close(self) -> None:
        """Stop the worker processes (idempotent)."""
        self._handed = None
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.close()


# ---- the worker's side -------------------------------------------------------------------------
class _WorkerState:
    """What a worker holds after its :class:`Setup`."""

    def __init__(self, setup: Setup):
        self.frontend, self.store = setup.frontend, setup.store
        self.memory = self.slots = None
        if setup.shared is not None:
            import mmap

            self.memory = mmap.mmap(setup.shared.fd, setup.shared.n_bytes)
            os.close(setup.shared.fd)
            self.slots = setup.shared.layout
        self._buffers: dict[str, np.ndarray] = {}

    def buffer(self, key: str, shape: tuple) -> np.ndarray:
        """A float32 array of ``shape`` kept for the next frame (no fresh 4 MB a frame)."""
        buf = self._buffers.get(key)
        if buf is None or buf.shape != shape:
            buf = self._buffers[key] = np.empty(shape, dtype=np.float32)
        return buf

    def run(self, task: Task) -> Done | Failed:
        import traceback

        c0 = time.process_time()
        try:
            cubes, read_s = task.cubes.load(self, task.position)
            det = self.frontend.detect(cubes)
            del cubes
            return Done(task.position, det, time.process_time() - c0, read_s)
        except Exception as exc:  # noqa: BLE001 - reported to the loop, which names the frame
            return Failed(task.position, type(exc).__name__, str(exc), traceback.format_exc())


def worker_main(data_fd: int) -> None:
    """Entry point of a front-end worker process: a :class:`Setup` then :class:`Task` messages
    pickled on stdin; :class:`Done` / :class:`Failed` (or :class:`SetupFailed`) pickled to
    ``data_fd`` in task order."""
    import queue
    import sys
    import threading
    import traceback

    inp = sys.stdin.buffer
    out = os.fdopen(data_fd, "wb", buffering=1 << 20)
    inbox: queue.Queue = queue.Queue()

    def receive() -> None:
        # a thread of its own: the loop's (large) cube messages are taken while a frame computes
        try:
            while True:
                inbox.put(pickle.load(inp))
        except (EOFError, OSError, pickle.UnpicklingError):
            pass
        os._exit(0)  # stdin closed: the loop is done, interrupted or dead; nothing to clean up

    def send(item) -> None:
        try:
            pickle.dump(item, out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()
        except OSError:  # the loop closed the pipe
            os._exit(0)

    threading.Thread(target=receive, daemon=True).start()
    try:
        state = _WorkerState(inbox.get())
    except Exception as exc:  # noqa: BLE001 - reported to the loop, which raises it
        send(SetupFailed(type(exc).__name__, str(exc), traceback.format_exc()))
        os._exit(1)
    while True:
        send(state.run(inbox.get()))
