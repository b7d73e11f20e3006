"""Ctrl-C: every long command stops within 2 s with "precomp: interrupted" and exit 130, writing nothing under a
final name, inside IPOPT (both optimizer stages) and in worker pools alike.

Each test starts ``python -m precomp`` in its own session, waits for a line on stderr that says where it is (the
controlled moment), sends SIGINT to the whole session as a terminal's Ctrl-C does, and measures the time to exit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from precomp.cli import main

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="sessions and /proc: Linux")

ROOT = Path(__file__).resolve().parents[2]
TESTS = ROOT / "tests"
SHORT_PART = TESTS / "regression" / "short_part.svg"
EXIT_LIMIT_S = 2.0


@dataclass
class Stopped:
    status: int
    exit_s: float
    stderr: str
    stdout: str
    session: int


def interrupt(argv: list[str], cwd: Path, marker: str | None, after_s: float, env: dict | None = None) -> Stopped:
    """Run ``precomp ARGV``; once ``marker`` is on stderr (and ``after_s`` more), Ctrl-C its session; time the exit."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "precomp", *map(str, argv)],
        cwd=cwd,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    err: list[bytes] = []
    out: list[bytes] = []

    def pump(stream, sink: list[bytes]) -> None:
        while chunk := stream.read1(65536):
            sink.append(chunk)

    threads = [threading.Thread(target=pump, args=a, daemon=True) for a in ((proc.stderr, err), (proc.stdout, out))]
    for t in threads:
        t.start()
    try:
        deadline = time.monotonic() + 120
        while marker is not None and marker.encode() not in b"".join(err):
            assert proc.poll() is None, f"exited ({proc.returncode}) before {marker!r}: {b''.join(err).decode()}"
            assert time.monotonic() < deadline, f"no {marker!r} in 120 s: {b''.join(err).decode()}"
            time.sleep(0.02)
        time.sleep(after_s)
        assert proc.poll() is None, f"finished before the interrupt: {b''.join(err).decode()}"
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        status = proc.wait(timeout=60)
        exit_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    for t in threads:
        t.join(timeout=5)
    return Stopped(status, exit_s, b"".join(err).decode(errors="replace"), b"".join(out).decode(), proc.pid)


def assert_interrupted(stopped: Stopped) -> None:
    """Exit 130 within EXIT_LIMIT_S, "interrupted" as the last line, no traceback, no process of it left."""
    print(f"exit status {stopped.status}, {stopped.exit_s:.2f} s from SIGINT to exit")  # shown with pytest -s
    assert stopped.status == 130, stopped.stderr
    assert stopped.exit_s < EXIT_LIMIT_S, f"{stopped.exit_s:.2f} s to exit"
    assert stopped.stderr.strip().splitlines()[-1] == "precomp: interrupted", stopped.stderr
    assert "Traceback" not in stopped.stderr, stopped.stderr
    deadline = time.monotonic() + 3.0  # the multiprocessing resource tracker leaves when it sees its parent gone
    while (left := session_processes(stopped.session)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not left, f"processes of the command still alive: {left}"


def session_processes(session: int) -> list[str]:
    """Command lines of the live processes in ``session`` (Linux /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[3]) == session and fields[0] != "Z":
            found.append((stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:120])
    return found


def files_in(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def sleeping_cell(spec) -> dict:
    """A sweep cell that takes a minute (the worker pool's stand-in for a long optimization)."""
    time.sleep(60)
    raise AssertionError("a sleeping cell should have been stopped")


# --------------------------------------------------------------------------- optimize: IPOPT in stage 1 and 2


def test_ctrl_c_inside_ipopt_in_stage_1_stops_optimize(tmp_path):
    out = tmp_path / "ref.csv"
    # letter r's first contour: stage 1 takes ~6 s; the first IPOPT iteration line comes within its first second
    argv = ["optimize", "letter_r", "--amax", "3", "--contour", "0", "-o", out]
    stopped = interrupt(argv, tmp_path, "stage 1: IPOPT iteration", after_s=0.5)
    assert_interrupted(stopped)
    assert "stage 2" not in stopped.stderr  # it was stopped in stage 1
    assert files_in(tmp_path) == []


def test_ctrl_c_inside_stage_2_stops_optimize_without_a_reference(tmp_path):
    # a part whose stage 2 outlasts the progress lines' 5 s spacing (the SQP solves the short part's in < 1 s)
    out = tmp_path / "ref.csv"
    stopped = interrupt(["optimize", "letter_u.svg", "--amax", "1", "-o", out], tmp_path, "stage 2: iteration", 0.3)
    assert_interrupted(stopped)
    assert "wrote" not in stopped.stdout
    assert files_in(tmp_path) == []  # no unconverged reference, no temporary file


# --------------------------------------------------------------------------- run, train, collect, sweep


def test_ctrl_c_in_run_writes_no_log(tmp_path):
    ref = tmp_path / "ref.csv"
    assert main(["baseline", "letter_r", "--time", "600", "-o", str(ref)]) == 0  # ~25 s on the simulated stage
    before = files_in(tmp_path)
    stopped = interrupt(["run", ref, "-o", tmp_path / "run.mcap"], tmp_path, None, after_s=3.0)
    assert_interrupted(stopped)
    assert files_in(tmp_path) == before


@pytest.fixture(scope="module")
def small_data(tmp_path_factory) -> Path:
    from precomp.workflows.collect import collect

    folder = tmp_path_factory.mktemp("data")
    collect(folder, 0.5, seed=0, progress=False)
    return folder


@pytest.mark.parametrize(("workers", "marker"), [(1, "training the x axis"), (2, "in 2 processes")])
def test_ctrl_c_in_train_writes_no_models(tmp_path, small_data, workers, marker):
    out = tmp_path / "models"
    argv = ["train", small_data, "-o", out, "--epochs", "200", "--workers", workers]
    stopped = interrupt(argv, tmp_path, marker, after_s=1.0)
    assert_interrupted(stopped)
    assert not out.exists() or files_in(out) == []


def test_ctrl_c_in_collect_stops_its_workers_and_leaves_only_whole_runs(tmp_path):
    from precomp.logs import read_run

    out = tmp_path / "data"
    stopped = interrupt(["collect", "-o", out, "--minutes", "10", "--workers", "2"], tmp_path, "collect (s", 2.0)
    assert_interrupted(stopped)
    names = files_in(out)
    assert not [n for n in names if n.endswith(".part")], names
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["complete"] is False  # resumable: a rerun keeps the whole runs and makes the rest
    assert len([n for n in names if n.endswith(".mcap")]) < len(manifest["runs"])
    for name in names:
        if name.endswith(".mcap"):
            read_run(out / name)


def test_ctrl_c_in_sweep_stops_its_worker_pool(tmp_path):
    out = tmp_path / "sweep"
    argv = ["sweep", "letter_r", "--amax", "1,2", "--workers", "2", "-o", out, "--baseline-factors", "none",
            "--cell-fn", "cli.test_interrupts:sleeping_cell"]  # fmt: skip
    env = {"PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    stopped = interrupt(argv, tmp_path, "sweep", after_s=2.5, env=env)
    assert_interrupted(stopped)
    assert not out.exists() or files_in(out) == []
