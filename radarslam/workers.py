"""Worker processes fed through pipes: the simulator's prefetch workers and the front-end's.

A worker is ``python -c CODE FD``: CODE imports its entry point (no re-import of the caller's
main script, as multiprocessing's spawn would do; no fork once gtsam / OpenBLAS threads run),
reads its tasks from stdin and writes its results to the inherited pipe FD. It exits when its
stdin closes.
"""

from __future__ import annotations

import os
import subprocess
import sys

#: a worker's numpy runs single-threaded: the workers and the consumer share the machine's cores
#: prctl option: the signal a process gets when its parent dies (linux/prctl.h)
PR_SET_PDEATHSIG = 1
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


#: exit code of a process stopped by SIGTERM (128 + 15, as a shell reports it)
SIGTERM_EXIT_CODE = 143


def _terminate(signum, frame) -> None:
    raise SystemExit(SIGTERM_EXIT_CODE)


def exit_on_sigterm() -> None:
    """Make SIGTERM take the same path as Ctrl-C: every ``finally`` / ``except BaseException``
    runs, so temporary files are removed and child processes stopped (``subprocess.run`` kills
    its child when an exception interrupts it). Call once from a program's entry point."""
    import signal

    signal.signal(signal.SIGTERM, _terminate)


def die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies (``prctl(PR_SET_PDEATHSIG)``), so
    that a worker killed with its parent (``kill -KILL``) is not re-parented to PID 1 and left
    running; a process-pool initializer. No effect where prctl is missing."""
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent died before the request took effect
        os._exit(1)


def set_pipe_size(fd: int, size: int = 1 << 20) -> None:
    """Enlarge a pipe (Linux): a large message in fewer round trips, and a first message sent
    without waiting for the worker to finish its imports."""
    try:
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, size)
    except (ImportError, AttributeError, OSError):
        pass


def worker_code(module: str) -> str:
    """The ``python -c`` code of a worker whose entry point is ``module.worker_main(data_fd)``.
    SIGINT is ignored first: Ctrl-C goes to the run, whose clean-up closes the worker's stdin."""
    return (
        "import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); import sys; "
        f"from {module} import worker_main; worker_main(int(sys.argv[1]))"
    )


def start_worker(code: str, extra_fds: tuple = ()):
    """(Popen, result pipe reader) of one worker running ``code`` (``extra_fds`` inherited)."""
    r_fd, w_fd = os.pipe()
    set_pipe_size(w_fd)
    env = dict(os.environ, **WORKER_ENV)
    # the worker imports radarslam from wherever this process did
    env["PYTHONPATH"] = os.pathsep.join([p for p in sys.path if p] + [env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-c", code, str(w_fd)], stdin=subprocess.PIPE, pass_fds=(w_fd, *extra_fds), env=env
        )
    except BaseException:
        os.close(r_fd)
        raise
    finally:
        os.close(w_fd)
    set_pipe_size(proc.stdin.fileno())
    return proc, os.fdopen(r_fd, "rb", buffering=1 << 20)


def stop_workers(workers: list) -> None:
    """Close every worker's pipes (each exits at EOF of its stdin), then reap them."""
    for proc, rfile in workers:
        for f in (proc.stdin, rfile):
            try:
                f.close()
            except OSError:
                pass
    for proc, _ in workers:
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def kill_worker(proc, rfile) -> None:
    """Stop one worker at once (its result is not wanted: the run stopped) and reap it; a
    worker that has exited already is only reaped."""
    if proc.poll() is None:
        proc.kill()
    stop_workers([(proc, rfile)])


def exit_code(proc) -> int | None:
    """The worker's exit code, or None while it still runs (for error messages)."""
    try:
        return proc.wait(timeout=2.0)
    except subprocess.TimeoutExpired:
        return None
