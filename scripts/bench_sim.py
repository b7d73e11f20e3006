#!/usr/bin/env python
"""How much faster than real time the simulated two-axis stage runs, on one core.

Runs a 10 s reference (a 20 mm circle traced repeatedly at 0.25 m/s plus a random jerk-limited part, within
the limits) through ``SimulatedStage.run`` several times (after a warm-up that compiles/loads the numba core)
and reports the median CPU time of a whole run (check, setpoints, core, sampling). The machine may be
shared: the load average is printed so that numbers can be compared.

Usage: ``scripts/bench_sim.py [--repeats N] [--seconds S]``; the last line is ``realtime_factor: N``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402


def reference(seconds: float, rate_hz: float = 400.0):
    """A smooth two-axis reference of ``seconds`` s: a circle ramped in and out, within the machine's limits."""
    from precomp.trajectory import Trajectory

    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    radius, speed = 0.02, 0.25
    ramp = np.clip(np.minimum(t, seconds - t) / 0.25, 0.0, 1.0)
    ramp = ramp * ramp * (3 - 2 * ramp)  # smoothstep: bounded acceleration at start and end
    phase = np.cumsum(ramp) * speed / radius / rate_hz
    return Trajectory(np.column_stack([radius * np.sin(phase), radius * (1 - np.cos(phase))]), rate_hz)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed runs (median reported)")
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run")
    args = parser.parse_args(argv)

    from precomp.machine import load_machine
    from precomp.trajectory import check_limits

    machine = load_machine()
    ref = reference(args.seconds)
    assert not check_limits(ref, machine.limits), "bench reference must be within limits"
    machine.run(ref, 0)  # warm-up: loads (or compiles) the cached numba core
    times = []
    for k in range(args.repeats):
        t0 = time.process_time()
        machine.run(ref, k)
        times.append(time.process_time() - t0)
    med = float(np.median(times))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"simulated: {ref.duration_s:.2f} s per run, {args.repeats} runs, controller 10 kHz, "
        f"{machine.substeps} plant sub-step(s)"
    )
    print(f"cpu time per run: median {med * 1e3:.1f} ms, min {min(times) * 1e3:.1f} ms, max {max(times) * 1e3:.1f} ms")
    print(f"load average (1 min): {load:.2f} on {os.cpu_count()} cores")
    print(f"realtime_factor: {ref.duration_s / med:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
