"""Issue 20 item 3, tried and not kept: the first try with stage 2 changed where the models are least sure.

Usage: python scripts/first_try_variants.py VARIANT [--parts all|NAME,...|FILE.svg,...] [--amax 1,3]
       [--seeds 0-5] [--speed-m-s 0.04] [--min-speed-m-s 0.001] [--fraction 0.0] [--smooth-gain 10]
       [--lowpass-hz 40] [--json]

The first try's worst samples are where the stage is slow (corners at 10-30 mm/s, an axis creeping or reversing):
there the models predict 3-5 µm and the machine gives 14-24 µm on every seed. Each VARIANT changes stage 2 there:

* ``band-slow``: leave room where the part is slow: the band stage 2 aims within is f(v) · μ per sample, f rising
  linearly from ``--fraction`` at standstill to ``[stage2] aim_band_fraction`` at the target's path speed
  ``--speed-m-s`` (m/s) and above.
* ``smooth-slow``: trust the models' corrections less where the part is slow: stage 2's smoothness weight on the
  correction's second differences is ``smooth_weight`` · (1 + ``--smooth-gain`` · (1 − v / v_s)) below v_s =
  ``--speed-m-s``.
* ``lowpass``: keep only the correction's slow part: stage 2's reference becomes r₀ + LP(r − r₀), r₀ stage 1's
  reference and LP a zero-phase second-order Butterworth low-pass at ``--lowpass-hz`` (the models mispredict the
  machine's response to a change of r most above 40 Hz, docs/results/refine.md).
* ``no-reversal``: no back-and-forth of an axis the part moves: where the target moves an axis at a speed between
  ``--min-speed-m-s`` and ``--speed-m-s`` (m/s), that axis's reference may not step against the target's direction
  (r_{i+1} − r_i has the sign of Ξ̄_{i+1} − Ξ̄_i, linear rows of stage 2's problem). Unconstrained, the first try's
  reference steps an axis back and forth where the target moves it one way: small moves that the networks credit
  with an effect the machine's friction denies (a 1 µm change of x where x stands still moves the output 0.2 µm where
  the networks predict 0.6, docs/optimization.md).

* ``push-cap``: where an axis starts (the ``[stage2] start_lead_s`` before the target starts it from rest and
  ``--after-s`` after), the reference may lead stage 1's r⁰ in the coming direction by at most ``--cap-um``.
* ``rest-hold``: where the target holds an axis at rest (slower than ``[stage2] start_rest_m_s``, beyond
  ``start_lead_s`` of its moves), the reference stays within ``--cap-um`` of stage 1's r⁰.

Each part is measured as ``scripts/first_try.py`` measures it (one optimization per a_max, the program and its
same-time baseline job run with every seed); ``first_try.py`` with the same arguments measures the package's own
stage 2. The variant is patched into ``precomp.optimize`` for this process only; the package has no such setting
(docs/results/settings_history.md says why).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import threading
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the scripts' own helpers

import numpy as np  # noqa: E402
from first_try import measure, parts_from, seeds_from  # noqa: E402

from precomp.optimize.ilc import path_speed  # noqa: E402

VARIANTS = ("band-slow", "smooth-slow", "lowpass", "no-reversal", "push-cap", "rest-hold")


def slowness(target: np.ndarray, rate_hz: float, speed_m_s: float) -> np.ndarray:
    """Per sample of ``target`` (M, 2) m: 1 at standstill, falling linearly to 0 at path speed ``speed_m_s``."""
    return 1.0 - np.clip(path_speed(target, rate_hz) / speed_m_s, 0.0, 1.0)


def band_slow(speed_m_s: float, fraction: float) -> None:
    """Stage 2's band f(v) · μ per sample in this process."""
    import precomp.optimize.beside as beside
    import precomp.optimize.stage2 as stage2

    package_problem_of = stage2.problem_of

    def problem_of(problem: Any, models: Any, start: Any, cfg: Any) -> Any:
        pb = package_problem_of(problem, models, start, cfg)
        slow = slowness(start.target, problem.rate_hz, speed_m_s)
        pb.tol[:] = problem.tol_m * (cfg.aim_band_fraction - (cfg.aim_band_fraction - fraction) * slow)
        return pb

    stage2.problem_of = problem_of
    beside.problem_of = problem_of  # it imported the name


def smooth_slow(speed_m_s: float, gain: float) -> None:
    """Stage 2's smoothness weight raised where the target is slow, in this process."""
    import scipy.sparse as sps

    import precomp.optimize.stage2 as stage2

    window = threading.local()  # the window being set up: _roughness is not told where it lies
    package_setup, package_roughness = stage2._WindowNLP.setup, stage2._roughness

    def setup(self: Any) -> Any:
        window.at = (self.pb, self.s, self.e)
        try:
            return package_setup(self)
        finally:
            window.at = None

    def roughness(L: int, nx: int, i_dr: int, weight: float) -> Any:
        at = getattr(window, "at", None)
        if weight <= 0 or L < 3 or at is None:
            return package_roughness(L, nx, i_dr, weight)
        pb, s, e = at
        slow = slowness(pb.target, pb.rate_hz, speed_m_s)[s:e]
        d2 = sps.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(L - 2, L))
        block = d2.T @ sps.diags(weight * (1.0 + gain * slow[1:-1])) @ d2
        out = sps.lil_matrix((nx, nx))
        out[i_dr : i_dr + 2 * L, i_dr : i_dr + 2 * L] = sps.block_diag([block, block])
        return out.tocsr()

    stage2._WindowNLP.setup = setup
    stage2._roughness = roughness


def lowpass(cutoff_hz: float) -> None:
    """Stage 2's reference replaced by r₀ + LP(r − r₀) (its predicted output with it), in this process."""
    from scipy.signal import butter, sosfiltfilt

    import precomp.optimize.pipeline as pipeline
    from precomp.optimize.stage2 import predict

    package_solve = pipeline.solve_stage2

    def solve_stage2(problem: Any, models: Any, start: Any, settings: Any, **options: Any) -> Any:
        result = package_solve(problem, models, start, settings, **options)
        sos = butter(2, cutoff_hz, fs=problem.rate_hz, output="sos")
        r = start.r0 + sosfiltfilt(sos, result.r - start.r0, axis=0)
        return dataclasses.replace(result, r=r, gamma=predict(models, r))

    pipeline.solve_stage2 = solve_stage2


def no_reversal(min_speed_m_s: float, max_speed_m_s: float) -> None:
    """Stage 2's reference may not step against the target's direction of an axis moving between the two speeds
    (m/s), in this process."""
    import precomp.optimize.stage2 as stage2

    package_input_rows = stage2._WindowNLP._input_rows

    def input_rows(self: Any, lin: Any, a: int) -> None:
        package_input_rows(self, lin, a)
        var = self.i_dr + a * self.L + np.arange(self.L)
        rows, c = stage2._difference_rows(var, self.wm.base_r[:, a] * stage2.UM, 1, self.nx)  # r[s+j+1] − r[s+j]
        step = np.diff(self.pb.target[self.s : self.e, a])
        speed = np.abs(step) * self.pb.rate_hz
        sign = np.where((speed > min_speed_m_s) & (speed < max_speed_m_s), np.sign(step), 0.0)
        held = sign != 0
        lo = np.where(sign > 0, 0.0, -np.inf)[held]
        hi = np.where(sign < 0, 0.0, np.inf)[held]
        lin.add(rows[held], c[held], lo, hi)

    stage2._WindowNLP._input_rows = input_rows


def starting(target_1d: np.ndarray, rate_hz: float, cfg: Any, after_s: float) -> np.ndarray:
    """Per sample: the sign of the coming move where an axis waits to start (stage 2's start rule's window) or
    started less than ``after_s`` ago, else 0."""
    from precomp.optimize.stage2 import start_directions

    step_sign = start_directions(target_1d, rate_hz, cfg.start_rest_m_s, cfg.start_lead_s)
    sign = np.r_[0.0, step_sign]  # step k -> the sample it leads to
    step = np.diff(np.asarray(target_1d, dtype=float))
    after = int(round(after_s * rate_hz))
    for k in np.flatnonzero((step_sign[:-1] != 0) & (step_sign[1:] == 0)) + 1:  # the step that starts the axis
        seg = slice(k + 1, min(k + 1 + after, sign.size))
        sign[seg] = np.where(sign[seg] == 0, np.sign(step[k]), sign[seg])
    return sign


def resting(target_1d: np.ndarray, rate_hz: float, cfg: Any) -> np.ndarray:
    """Per sample: whether the target holds the axis at rest, beyond ``start_lead_s`` of its moves."""
    x = np.asarray(target_1d, dtype=float)
    fast = np.abs(np.diff(x)) * rate_hz > cfg.start_rest_m_s
    moving = np.r_[False, fast] | np.r_[fast, False]
    m = int(round(cfg.start_lead_s * rate_hz))
    return ~(np.convolve(moving.astype(float), np.ones(2 * m + 1), mode="same") > 0)


def bounds_about_r0(kind: str, cap_um: float, after_s: float) -> None:
    """Stage 2's r within ``cap_um`` of stage 1's r⁰ where ``kind`` (push-cap, rest-hold) says, in this process."""
    import precomp.optimize.beside as beside
    import precomp.optimize.stage2 as stage2

    cap = cap_um * 1e-6
    package_problem_of, package_bounds = stage2.problem_of, stage2._WindowNLP._variable_bounds

    def problem_of(problem: Any, models: Any, start: Any, cfg: Any) -> Any:
        pb = package_problem_of(problem, models, start, cfg)
        lo, hi = np.full(start.r0.shape, -np.inf), np.full(start.r0.shape, np.inf)
        for a in (0, 1):
            if kind == "push-cap":
                sign = starting(start.target[:, a], problem.rate_hz, cfg, after_s)
                hi[sign > 0, a] = start.r0[sign > 0, a] + cap
                lo[sign < 0, a] = start.r0[sign < 0, a] - cap
            else:
                held = resting(start.target[:, a], problem.rate_hz, cfg)
                lo[held, a], hi[held, a] = start.r0[held, a] - cap, start.r0[held, a] + cap
        pb.r_lo, pb.r_hi = lo, hi  # read by the window's bounds below
        return pb

    def variable_bounds(self: Any) -> None:
        package_bounds(self)
        for a in range(2):
            sl = slice(self.i_dr + a * self.L, self.i_dr + (a + 1) * self.L)
            base = self.wm.base_r[:, a]
            self.lbx[sl] = np.maximum(self.lbx[sl], (self.pb.r_lo[self.s : self.e, a] - base) * stage2.UM)
            self.ubx[sl] = np.minimum(self.ubx[sl], (self.pb.r_hi[self.s : self.e, a] - base) * stage2.UM)

    stage2.problem_of = problem_of
    beside.problem_of = problem_of  # it imported the name
    stage2._WindowNLP._variable_bounds = variable_bounds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("variant", choices=VARIANTS, help="what changes in stage 2 (see the module docstring)")
    ap.add_argument("--parts", default="all", help="all, bundled part names or SVG files (comma list)")
    ap.add_argument("--amax", default="1,3", help="output acceleration limits, m/s² (comma list)")
    ap.add_argument("--seeds", default="0-5", help="machine seeds: a range A-B or a comma list")
    ap.add_argument("--speed-m-s", type=float, default=0.04, help="path speed below which the part is slow, m/s")
    ap.add_argument(
        "--min-speed-m-s", type=float, default=1e-3, help="no-reversal: the axis speed above which it holds, m/s"
    )
    ap.add_argument("--fraction", type=float, default=0.0, help="band-slow: the band at standstill, a share of μ")
    ap.add_argument("--smooth-gain", type=float, default=10.0, help="smooth-slow: the weight's rise at standstill")
    ap.add_argument("--lowpass-hz", type=float, default=40.0, help="lowpass: the correction's cut-off, Hz")
    ap.add_argument("--cap-um", type=float, default=20.0, help="push-cap, rest-hold: the bound about r0, µm")
    ap.add_argument("--after-s", type=float, default=0.025, help="push-cap: how long after a start it holds, s")
    ap.add_argument("--json", action="store_true", help="print one JSON line per part and a_max")
    args = ap.parse_args(argv)
    if not args.speed_m_s > 0 or not 0 <= args.fraction <= 1 or args.smooth_gain < 0 or not args.lowpass_hz > 0:
        ap.error("--speed-m-s and --lowpass-hz must be positive, --fraction within [0, 1], --smooth-gain >= 0")
    if not 0 <= args.min_speed_m_s < args.speed_m_s:
        ap.error("--min-speed-m-s must be within [0, --speed-m-s)")
    if args.cap_um < 0 or args.after_s < 0:
        ap.error("--cap-um and --after-s must be >= 0")
    if args.variant == "band-slow":
        band_slow(args.speed_m_s, args.fraction)
    elif args.variant == "smooth-slow":
        smooth_slow(args.speed_m_s, args.smooth_gain)
    elif args.variant == "lowpass":
        lowpass(args.lowpass_hz)
    elif args.variant == "no-reversal":
        no_reversal(args.min_speed_m_s, args.speed_m_s)
    else:
        bounds_about_r0(args.variant, args.cap_um, args.after_s)
    seeds = seeds_from(args.seeds)
    for source in parts_from(args.parts):
        for a in (float(v) for v in args.amax.split(",")):
            row = measure(source, a, seeds, None)
            if args.json:
                print(json.dumps(row, ensure_ascii=False), flush=True)
            else:
                print(
                    f"{row['part']} a_max {a:g}: measured L∞ worst {row['measured_linf_um_worst']:.1f} µm, "
                    f"improvement {row['improvement_l1_l2_linf_pct_mean']} %, "
                    f"{'met' if row['criteria_met'] else 'NOT met'}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
