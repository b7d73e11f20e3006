"""precomp._workers: single-threaded workers whatever the caller's environment; pools and solvers stop on Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from precomp._workers import THREAD_VARS, call_interruptibly, interruptible, running, worker_pool

linux = pytest.mark.skipif(sys.platform != "linux", reason="/proc/self/environ: Linux")


def _probe(_: int) -> dict:
    """A worker's view: the environment it was started with (before any import), SIGINT, torch's threads."""
    with open("/proc/self/environ", "rb") as fh:
        start_env = dict(v.split(b"=", 1) for v in fh.read().split(b"\0") if b"=" in v)
    torch_threads = None
    try:
        import torch

        torch_threads = torch.get_num_threads()
    except ImportError:
        pass
    return {
        "env": {k: start_env.get(k.encode(), b"").decode() for k in THREAD_VARS},
        "sigint_ignored": signal.getsignal(signal.SIGINT) == signal.SIG_IGN,
        "torch_threads": torch_threads,
    }


def _sleep(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


@linux
def test_workers_start_single_threaded_whatever_the_caller_set(monkeypatch):
    for var in THREAD_VARS:
        monkeypatch.setenv(var, "4")
    with worker_pool(2) as pool:
        seen = list(pool.map(_probe, range(2)))
    for worker in seen:
        assert worker["env"] == dict.fromkeys(THREAD_VARS, "1")
        assert worker["sigint_ignored"]  # Ctrl-C is the parent's to handle
        assert worker["torch_threads"] in (None, 1)
    assert all(os.environ[var] == "4" for var in THREAD_VARS)  # the caller's own environment is left as it was


def test_a_pool_left_by_an_interrupt_terminates_its_workers_at_once():
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt), worker_pool(2) as pool:
        futures = [pool.submit(_sleep, 30.0) for _ in range(4)]
        time.sleep(1.0)  # the workers are busy
        processes = list(pool._processes.values())
        raise KeyboardInterrupt
    assert time.monotonic() - t0 < 5.0
    assert processes and not any(running(p.pid) for p in processes)
    assert all(f.cancelled() or f.done() for f in futures)


def test_a_pool_left_normally_waits_for_its_results():
    with worker_pool(2) as pool:
        futures = [pool.submit(_sleep, 0.1) for _ in range(3)]
    assert [f.result() for f in futures] == [0.1, 0.1, 0.1]


def test_interruptible_raises_a_ctrl_c_that_the_block_swallowed():
    """As CasADi does inside IPOPT: the KeyboardInterrupt becomes a failed solve, the guard raises it again."""
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), interruptible():
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
        except KeyboardInterrupt:
            pass  # swallowed
    assert signal.getsignal(signal.SIGINT) is before
    with interruptible():  # no Ctrl-C: nothing raised
        pass


def test_call_interruptibly_returns_the_result_and_raises_the_error():
    assert call_interruptibly(divmod, 7, 2) == (3, 1)
    with pytest.raises(ZeroDivisionError):
        call_interruptibly(divmod, 1, 0)


def test_call_interruptibly_stops_on_ctrl_c_before_the_kernel_returns():
    import threading

    threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT)).start()
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        call_interruptibly(time.sleep, 5.0)  # time.sleep releases the GIL, as a nogil kernel does
    assert time.monotonic() - t0 < 1.5


@pytest.mark.parametrize("quiet", [False, True])
def test_the_resource_tracker_keeps_quiet_about_a_pool_left_by_an_interrupt(quiet):
    """A process that leaves with locks still registered (as the CLI does after Ctrl-C, by ``os._exit``): the
    resource tracker warns of leaked semaphores unless the pool's filter is set (it still cleans them up)."""
    code = (
        "import multiprocessing as mp, os\n"
        "from precomp._workers import _quiet_resource_tracker\n"
        + ("_quiet_resource_tracker()\n" if quiet else "")
        + "lock = mp.get_context('spawn').Lock()\n"
        "os._exit(0)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == 0
    assert ("leaked semaphore" in done.stderr) is not quiet, done.stderr
