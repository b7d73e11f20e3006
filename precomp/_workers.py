"""Worker processes and Ctrl-C: pools whose workers run single-threaded BLAS and torch and stop with the caller.

``concurrent.futures`` does not limit BLAS threads; with two OpenBLAS threads on a 2-core machine small linear
algebra ran 10-100x slower, and results differed in the last bits from a single-threaded run, so every worker pool
in precomp is made here. Its workers start with one BLAS / OpenMP / numba thread whatever the caller's environment
says (the variables are set for the spawned process itself, before it imports NumPy) and one torch thread.

Ctrl-C: the workers ignore SIGINT and the pool is stopped by its caller (:meth:`WorkerPool.__exit__` on an
exception terminates the workers rather than waiting for them). :func:`interruptible` wraps calls into C solvers
(IPOPT through CasADi, OSQP) that catch a Ctrl-C and return a failed solve: it raises the KeyboardInterrupt again.
:func:`call_interruptibly` runs a long compiled kernel that releases the GIL so that Ctrl-C need not wait for it.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def single_threaded() -> None:
    """Limit BLAS/OpenMP/numba (environment, for what is loaded later) and torch (if loaded) to one thread."""
    for var in THREAD_VARS:
        os.environ[var] = "1"
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def usable_cpus() -> int:
    """The CPUs this process may run on: its affinity where the OS tells it, else ``os.cpu_count()``; at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


_IN_WORKER = False


def in_worker() -> bool:
    """Whether this process is one of a pool's workers (which share the cores with their siblings)."""
    return _IN_WORKER


def _init_worker() -> None:
    """A worker's start: Ctrl-C is the parent's to handle (it stops the pool); one thread everywhere."""
    global _IN_WORKER
    _IN_WORKER = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    single_threaded()


class _SingleThreadedProcess(mp.context.SpawnProcess):
    """A spawned process with one thread in every ``THREAD_VARS`` and SIGINT ignored from its first instruction
    (an ignored signal stays ignored across exec, so a Ctrl-C while it starts prints no traceback)."""

    def start(self) -> None:
        saved = {var: os.environ.get(var) for var in THREAD_VARS}
        os.environ.update(dict.fromkeys(THREAD_VARS, "1"))
        main = threading.current_thread() is threading.main_thread()
        handler = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            super().start()
        finally:
            if main:
                signal.signal(signal.SIGINT, handler if handler is not None else signal.SIG_DFL)
            for var, value in saved.items():
                if value is None:
                    os.environ.pop(var, None)
                else:
                    os.environ[var] = value


class _SingleThreadedContext(mp.context.SpawnContext):
    Process = _SingleThreadedProcess


class WorkerPool(ProcessPoolExecutor):
    """A process pool that, left by an exception (Ctrl-C included), terminates its workers instead of waiting."""

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> bool:
        if exc_type is None:
            self.shutdown(wait=True)
        else:
            self.stop()
        return False

    def stop(self) -> None:
        """Cancel what has not started and terminate the workers now (their results are lost); every future is done
        or cancelled on return."""
        processes = list((getattr(self, "_processes", None) or {}).values())
        manager = getattr(self, "_executor_manager_thread", None)  # shutdown() drops the reference: take it first
        for proc in processes:
            with contextlib.suppress(Exception):
                proc.terminate()
        self.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            with contextlib.suppress(Exception):
                proc.join(timeout=1.0)
                if running(proc.pid):  # SIGTERM not acted on within a second (a loaded machine): SIGKILL
                    proc.kill()
                    proc.join(timeout=1.0)
        # the executor's manager thread marks the dead workers' futures broken: let it, so that every future is
        # done or cancelled when the pool is left (it ends once it sees the workers gone)
        if manager is not None:
            with contextlib.suppress(Exception):
                manager.join(timeout=2.0)


def running(pid: int | None) -> bool:
    """Whether process ``pid`` still runs (not gone, not a zombie). ``Process.is_alive`` cannot tell once the
    executor's own thread has reaped the child: its ``waitpid`` then fails and it reports the child alive."""
    if pid is None:
        return False
    if Path("/proc").is_dir():  # Linux: the process's state, Z for a zombie; no entry once it is reaped
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
        except (OSError, IndexError):
            return False
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


_QUIET_TRACKER = "ignore::UserWarning:multiprocessing.resource_tracker"


def _quiet_resource_tracker() -> None:
    """Keep multiprocessing's resource tracker (a process of its own, started with the pool's first lock, which
    takes its warning filters from ``PYTHONWARNINGS``) from printing "leaked semaphore" after a Ctrl-C: the pool's
    locks are then already unlinked ("No such file or directory"), and it cleans up whatever is left anyway."""
    current = os.environ.get("PYTHONWARNINGS", "")
    if _QUIET_TRACKER not in current.split(","):
        os.environ["PYTHONWARNINGS"] = f"{current},{_QUIET_TRACKER}" if current else _QUIET_TRACKER


def worker_pool(workers: int) -> WorkerPool:
    """A pool of ``workers`` spawned processes, each single-threaded, that ignore Ctrl-C (the caller stops them)."""
    _quiet_resource_tracker()
    return WorkerPool(max_workers=workers, mp_context=_SingleThreadedContext(), initializer=_init_worker)


def call_interruptibly(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a helper thread while the main thread waits, so that Ctrl-C stops the caller at once.

    For compiled kernels that release the GIL (numba's ``nogil=True``): Python only handles a signal between
    bytecodes of the main thread, so a run of minutes in one kernel call would otherwise ignore Ctrl-C until it
    returns. On KeyboardInterrupt the kernel finishes in the background and its result is dropped.
    """
    if threading.current_thread() is not threading.main_thread():
        return fn(*args)
    result: list[Any] = []
    error: list[BaseException] = []

    def target() -> None:
        try:
            result.append(fn(*args))
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            error.append(exc)

    worker = threading.Thread(target=target, name="precomp-kernel", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.05)
    if error:
        raise error[0]
    return result[0]


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Raise KeyboardInterrupt after the block if Ctrl-C (SIGINT) came during it, even if the block swallowed it.

    CasADi turns a KeyboardInterrupt inside IPOPT into a failed solve (``NonIpopt_Exception_Thrown``) and the
    solvers' callers keep the best iterate of a failed solve; this guard makes the interrupt stop the command.
    Outside the main thread, or where SIGINT is ignored, it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if previous in (signal.SIG_IGN, None):
        yield
        return
    received: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        received.append(signum)
        if callable(previous):
            previous(signum, frame)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if received:
        raise KeyboardInterrupt
