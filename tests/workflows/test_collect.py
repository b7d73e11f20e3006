"""Identification excitation and data collection: limits, determinism, resumable collect."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from precomp.errors import PrecompError
from precomp.excite import (
    CONFIG_PATH,
    SHARP_KINDS,
    ExciteSettings,
    default_limits,
    load_config,
    random_trajectory,
    rectilinear_contour,
    shapes,
    timelaw_shapes,
)
from precomp.logs import Run, read_run
from precomp.machine import setpoints
from precomp.machine.base import Machine
from precomp.machine.presets import DEFAULT_PRESET, load_preset
from precomp.trajectory import Limits, Trajectory, check_limits, derivatives
from precomp.workflows.collect import collect, make_plan

TESTS = Path(__file__).resolve().parents[1]  # tests/: the root the test modules import from


class LagMachine(Machine):
    """A stand-in machine: a first-order lag per axis plus seeded noise; optionally slow or failing."""

    def __init__(self, delay_s: float = 0.0, fail_after: int | None = None) -> None:
        preset = load_preset(DEFAULT_PRESET)
        super().__init__(
            {"machine": {"name": "lag", "kind": "simulated_stage", "axes": ["x", "y"]}, "limits": preset["limits"]}
        )
        self.delay_s = delay_s
        self.fail_after = fail_after
        self.calls = 0

    def run(self, reference: Trajectory, seed: int = 0) -> Run:
        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise RuntimeError("machine failed")
        time.sleep(self.delay_s)
        self.check(reference)
        alpha = 0.3
        y = np.empty_like(reference.r)
        y[0] = reference.r[0]
        for k in range(1, reference.n):
            y[k] = y[k - 1] + alpha * (reference.r[k] - y[k - 1])
        y += np.random.default_rng(seed).standard_normal(y.shape) * 1e-7
        return Run(reference, y, np.zeros(reference.n, bool), {"machine": self.name, "seed": seed})


def small_config() -> ExciteSettings:
    """The default excitation settings with 2-4 s runs, to keep tests short."""
    return load_config().with_plan(run_duration_s=(2.0, 4.0))


# --------------------------------------------------------------------------- excitation


@pytest.mark.parametrize("make", [random_trajectory, shapes, timelaw_shapes])
def test_excitation_is_within_limits_and_workspace_margin(make: Any) -> None:
    limits = default_limits()
    margin = load_config().workspace_margin_m
    smooth = load_config().with_shapes(sharp_fraction=0.0)  # the sharp shapes may exceed a_max: see the next tests
    for seed in range(4):
        traj = make(np.random.default_rng(seed), 8.0, config=smooth)
        assert check_limits(traj, limits) == []
        assert traj.rate_hz == 400.0 and traj.axes == ("x", "y")
        assert np.all(traj.r >= limits.position_m[:, 0] + margin - 1e-12)
        assert np.all(traj.r <= limits.position_m[:, 1] - margin + 1e-12)
        assert 8.0 <= traj.duration_s <= 8.0 + 25.0
        vel, _ = derivatives(traj)
        assert np.abs(vel[1]).max() < 0.01 and np.abs(vel[-2]).max() < 0.01  # starts and ends at rest


def test_excitation_respects_tighter_limits() -> None:
    tight = Limits.from_values([[-0.05, 0.05], [-0.02, 0.1]], 0.2, 2.0)
    smooth = load_config().with_shapes(sharp_fraction=0.0)
    for make in (random_trajectory, shapes):
        traj = make(np.random.default_rng(5), 10.0, tight, smooth)
        assert check_limits(traj, tight) == []
        vel, acc = derivatives(traj)
        assert np.abs(acc).max() <= 2.0 and np.abs(vel).max() <= 0.2


def test_timelaw_shapes_keep_the_limits_of_a_slow_machine() -> None:
    """On a machine of low limits the fastest time law, sampled, would accelerate beyond them where it is slow (its
    points last longer than a sample there) and its correction alone could: each is planned on closer points,
    played slower or scaled down until the samples keep within them; the shapes still stop at their corners."""
    changed = 0
    for v_max, a_max in ((0.05, 1.0), (0.1, 2.0), (0.3, 8.0)):
        slow = Limits.from_values([[0.0, 0.06], [0.0, 0.05]], v_max, a_max)
        for seed in range(3):
            traj = timelaw_shapes(np.random.default_rng(seed), 6.0, slow)
            assert check_limits(traj, slow) == []
            drawn = traj.meta["shapes"]
            assert all(d["time_law"] == "fastest" for d in drawn)
            changed += sum(any(k in d for k in ("spacing_m", "stretch", "correction_share")) for d in drawn)
            vel, _ = derivatives(traj)
            speed = np.hypot(*vel.T)
            assert speed.max() > 0.3 * v_max  # not crawling: the law still runs near the machine's speed
    assert changed > 0  # the low limits made the adjustments happen (the bundled machines never need them)


def test_only_sharp_shapes_exceed_the_acceleration_limit() -> None:
    """Constant-speed shapes (baseline-like) may make the limiter act; nothing else does, velocity never."""
    margin = load_config().workspace_margin_m
    limits = default_limits()
    for seed in range(4):
        traj = shapes(np.random.default_rng(seed), 15.0)
        kinds = [v.kind for v in check_limits(traj, limits)]
        assert "position" not in kinds and "velocity" not in kinds
        assert np.all(traj.r >= limits.position_m[:, 0] + margin - 1e-12)
        assert np.all(traj.r <= limits.position_m[:, 1] - margin + 1e-12)
        if kinds:
            assert any(d["kind"] in SHARP_KINDS for d in traj.meta["shapes"])


def test_timelaw_shapes_are_sharp_shapes_stopping_at_corners() -> None:
    """Time-law shapes: only sharp kinds, each on its own time law, nearly stopping at corners, within limits."""
    limits = default_limits()
    for seed in range(3):
        traj = timelaw_shapes(np.random.default_rng(seed), 10.0)
        drawn = traj.meta["shapes"]
        assert drawn and all(d["kind"] in SHARP_KINDS and d["time_law"] == "fastest" for d in drawn)
        assert check_limits(traj, limits) == []  # unlike the constant-speed sharp shapes, nothing is clipped
        vel, acc = derivatives(traj)
        # a fastest time law accelerates at a limit and slows down at every corner, not only where a shape starts
        # and ends (the constant-speed shapes slow down about twice per shape: 4-12 times for 2-5 shapes)
        slow = np.hypot(*vel.T) < 0.1 * np.hypot(*vel.T).max()
        assert np.count_nonzero(slow[1:] & ~slow[:-1]) > 3 * len(drawn)
        assert np.abs(acc).max() > 0.25


def test_excitation_is_deterministic_for_a_seed() -> None:
    for make in (random_trajectory, shapes, timelaw_shapes):
        a = make(np.random.default_rng(11), 5.0)
        b = make(np.random.default_rng(11), 5.0)
        c = make(np.random.default_rng(12), 5.0)
        assert a.r.tobytes() == b.r.tobytes() and a.meta == b.meta
        assert a.r.shape != c.r.shape or not np.array_equal(a.r, c.r)


def test_excitation_is_varied() -> None:
    """Peak speeds and accelerations span a wide range across runs; shapes use all three kinds."""
    peaks_v, peaks_a = [], []
    for seed in range(6):
        vel, acc = derivatives(random_trajectory(np.random.default_rng(seed), 10.0))
        peaks_v.append(np.abs(vel).max())
        peaks_a.append(np.abs(acc).max())
    assert max(peaks_v) / min(peaks_v) > 1.5 and max(peaks_v) > 0.1
    assert max(peaks_a) > 2.0
    kinds = set()
    for seed in range(11):
        kinds |= {s["kind"] for s in shapes(np.random.default_rng(seed), 15.0).meta["shapes"]}
    assert kinds == {"circle", "polygon", "spiral", *SHARP_KINDS}


def test_rectilinear_contours_are_closed_axis_parallel_and_within_their_circle() -> None:
    """Every edge of a rectilinear contour runs along x or y (or is a fillet arc); it closes and stays in place."""
    import shapely

    centre, radius = np.array([0.05, -0.02]), 0.03
    for seed in range(20):
        path = rectilinear_contour(np.random.default_rng(seed), centre, radius)
        assert np.allclose(path[0], path[-1])
        assert np.all(np.hypot(*(path - centre).T) <= radius * (1 + 1e-9))
        d = np.diff(path, axis=0)
        long_edges = np.hypot(*d.T) > 2e-3  # longer than the longest fillet arc step at 0.2° (20 mm x 3.5 mrad)
        assert np.all(np.min(np.abs(d[long_edges]), axis=1) < 1e-12)
        assert shapely.LinearRing(path[:-1]).is_simple  # no self-intersection


# --------------------------------------------------------------------------- plan and collect


def test_plan_is_deterministic_and_extends() -> None:
    short, long = make_plan(2.0, seed=4), make_plan(6.0, seed=4)
    assert make_plan(2.0, seed=4) == short
    assert long[: len(short)] == short and len(long) > len(short)
    assert sum(e["duration_s"] for e in short) >= 120.0
    assert {e["kind"] for e in make_plan(20.0, seed=4)} == {"random", "shapes", "timelaw"}
    assert len({e["trajectory_seed"] for e in long}) == len(long)
    assert make_plan(2.0, seed=5) != short


def signatures(paths: list[Path]) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in paths}


def test_collect_writes_runs_and_manifest(tmp_path: Path) -> None:
    cfg = small_config()
    files = collect(tmp_path / "ds", 0.2, seed=2, machine=LagMachine(), progress=False, config=cfg)
    plan = make_plan(0.2, 2, cfg)
    assert [f.name for f in files] == [e["file"] for e in plan]
    manifest = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert manifest["complete"] is True and manifest["runs"] == plan and manifest["seed"] == 2
    run = read_run(files[0])
    assert run.meta["excitation"] == plan[0]["kind"] and run.meta["seed"] == plan[0]["machine_seed"]
    assert json.loads(run.source[1])["trajectory_seed"] == plan[0]["trajectory_seed"]
    assert run.reference.duration_s >= plan[0]["duration_s"]
    with pytest.raises(PrecompError, match="seed"):
        collect(tmp_path / "ds", 0.2, seed=3, machine=LagMachine(), progress=False, config=cfg)


def test_failed_collect_leaves_no_half_file_and_resumes(tmp_path: Path) -> None:
    cfg = small_config()
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="machine failed"):
        collect(out, 0.3, seed=1, machine=LagMachine(fail_after=3), progress=False, config=cfg)
    plan = make_plan(0.3, 1, cfg)
    done = sorted(out.glob("run_*.mcap"))
    assert [p.name for p in done] == [e["file"] for e in plan[:3]]
    assert not list(out.glob(".*part"))
    before = signatures(done)
    machine = LagMachine()
    files = collect(out, 0.3, seed=1, machine=machine, progress=False, config=cfg)
    assert machine.calls == len(plan) - 3  # only the missing runs were made
    assert {k: v for k, v in signatures(files).items() if k in before} == before  # finished files untouched
    fresh = collect(tmp_path / "fresh", 0.3, seed=1, machine=LagMachine(), progress=False, config=cfg)
    for a, b in zip(files, fresh, strict=True):
        ra, rb = read_run(a), read_run(b)
        assert ra.measured.tobytes() == rb.measured.tobytes() and ra.meta == rb.meta


def test_killed_collect_leaves_no_half_file_and_resumes(tmp_path: Path) -> None:
    """SIGKILL a collect in a subprocess while it writes, then resume it."""
    out = tmp_path / "ds"
    code = (
        f"import sys; sys.path.insert(0, {str(TESTS)!r})\n"
        "from workflows.test_collect import LagMachine, small_config\n"
        "import time, precomp.logs as logs\n"
        "from precomp.workflows.collect import collect\n"
        "write = logs._write_samples\n"
        # slow writes, so that the kill lands while a file is half written
        "logs._write_samples = lambda *a: (write(*a), time.sleep(0.5))\n"
        f"collect({str(out)!r}, 0.4, seed=9, machine=LagMachine(), progress=False, config=small_config())\n"
    )
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if len(list(out.glob("run_*.mcap"))) >= 2 and list(out.glob(".run_*.part")):
                break  # a third run is being written
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    plan = make_plan(0.4, 9, small_config())
    done = sorted(out.glob("run_*.mcap"))
    assert 2 <= len(done) < len(plan)
    assert len(list(out.glob(".run_*.part"))) == 1  # killed while writing the next run
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a half-written file would read with a truncation warning
        for p in done:
            read_run(p)
    before = signatures(done)
    files = collect(out, 0.4, seed=9, machine=LagMachine(), progress=False, config=small_config())
    assert [f.name for f in files] == [e["file"] for e in plan] and all(f.is_file() for f in files)
    assert {k: v for k, v in signatures(files).items() if k in before} == before
    assert not list(out.glob(".*part"))  # the killed writer's temporary file was cleaned up


def test_parallel_collect_matches_serial(tmp_path: Path) -> None:
    cfg = small_config()
    serial = collect(tmp_path / "a", 0.15, seed=6, workers=1, machine=LagMachine(), progress=False, config=cfg)
    parallel = collect(tmp_path / "b", 0.15, seed=6, workers=2, machine=LagMachine(), progress=False, config=cfg)
    assert len(serial) >= 2
    for a, b in zip(serial, parallel, strict=True):
        assert read_run(a).measured.tobytes() == read_run(b).measured.tobytes()


def test_cli_collect_on_the_simulated_stage(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One short run on the real default machine: its limiter acts only if the excitation exceeds a limit."""
    from precomp.cli import main

    pytest.importorskip("precomp.machine.simulated_stage")
    assert main(["collect", "-o", str(tmp_path / "ds"), "--minutes", "0.1", "--seed", "3", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["runs"] == 1
    run = read_run(tmp_path / "ds" / "run_00000.mcap")
    assert run.meta["machine"] == DEFAULT_PRESET
    violations = check_limits(run.reference, default_limits())
    assert run.meta["limiter_active"] is bool(run.limiter.any()) is bool(violations)
    assert {v.kind for v in violations} <= {"acceleration"}
    assert np.abs(run.measured - setpoints(run)).max() < 5e-3  # it followed the (limited) reference


def test_cli_collect_and_learn_take_excitation_settings(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--excite FILE``: the data set is made (and its hash recorded) with that file's settings; a bad file is
    refused in one line, nothing collected; a data set begun with other settings is not resumed."""
    from precomp.cli import main
    from precomp.workflows.collect import recipe_hash

    pytest.importorskip("precomp.machine.simulated_stage")
    package = CONFIG_PATH.read_text(encoding="utf-8")
    changed = tmp_path / "excite.toml"
    changed.write_text(package.replace("timelaw_fraction = 0.2", "timelaw_fraction = 0.5"))
    assert load_config(changed).plan.timelaw_fraction == 0.5
    ds = tmp_path / "ds"
    argv = ["collect", "-o", str(ds), "--minutes", "0.1", "--seed", "3", "--no-progress"]
    assert main([*argv, "--excite", str(changed)]) == 0
    capsys.readouterr()
    manifest = json.loads((ds / "dataset.json").read_text())
    assert manifest["excite_config_hash"] == recipe_hash(load_config(changed)) != recipe_hash(load_config())
    bad = tmp_path / "bad.toml"
    bad.write_text(package.replace("timelaw_fraction = 0.2", "timelaw_fraction = 0.9"))
    for command in (
        ["collect", "-o", str(tmp_path / "other"), "--minutes", "0.1"],
        ["learn", "-o", str(tmp_path / "m")],
    ):
        assert main([*command, "--excite", str(bad), "--no-progress"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("precomp: error: --excite: ") and "timelaw_fraction" in lines[0]
    assert not (tmp_path / "other").exists() and not (tmp_path / "m").exists()
    assert main([*argv, "--minutes", "0.2"]) == 2  # resuming with the package's settings: another recipe
    assert "excit" in capsys.readouterr().err


def test_the_collect_bar_counts_whole_seconds_up_to_its_total(capsys) -> None:
    from precomp.workflows.collect import _MotionBar

    durations = [12.3, 40.25, 0.333, 7.117]  # 60.0 s, each a fraction of a second off the whole
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # tqdm warns when a bar passes its total ("clamping frac")
        with _MotionBar(sum(durations), 0.0, enabled=True) as bar:
            for d in durations:
                bar.advance(d)
            assert bar._bar.total == 60 and bar._bar.n == 60
    assert "60/60" in capsys.readouterr().err
