"""Time the reference optimization: stage 1 at N points, stage 2 at M samples (median of several runs).

Usage: python scripts/bench_optimize.py [--stage 1|2|all] [--points 1000] [--runs 3] [--part PART.svg]
       [--model lti.json [--against-model other.json]] [--samples 1000] [--ann-dir models] [--train-epochs 15]
       [--seed 0] [--solver ipopt|sqp] [--against REV] [--json]

``--against-model FILE`` times stage 1 with a second LTI model in the same runs (interleaved) and gives the ratio of
its median to ``--model``'s (``"against_model_s"``, ``"against_model_ratio"`` in the JSON).
``--against REV`` runs REV's own copy of this benchmark in a temporary git worktree of REV, in the same
invocation right after this revision's, and reports each stage's speed-up (REV's median seconds / this one's) and
stage 2's cost ratio (this revision's predicted cost Σ‖γ − Ξ̄‖² over REV's, at --samples), so a speed claim is a
ratio measured side by side. ``--json`` prints ``{"stage1": {"this_s", "against_s", "speedup"}, "stage2":
{"this_s", "against_s", "speedup", "cost_ratio"}}`` (the against fields only with --against).

Stage 1 solves the minimum-time contouring problem (paper eq. 8) on the part's first contour with
a_max = 1 m/s², v_max = 1.5 m/s, μ = 20 µm. Without --model (or when the file is missing) the LTI
model is a toy closed loop: per axis a 2nd-order loop (20 / 25 Hz, ζ = 0.7, unit DC gain). Each run
includes building the NLP and the initial guess. Stage 2 (paper eq. 10) refines a 400 Hz corner target
through the per-axis ANNs (shipped ones from --ann-dir, else a paper-size stand-in trained for --train-epochs
epochs on a toy nonlinear axis), at M = 400 and --samples. Wall and CPU seconds are both printed because the
development machines are shared: the load average is printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def toy_lti(f_hz: tuple[float, float] = (20.0, 25.0), zeta: float = 0.7) -> Any:
    """Two decoupled 2nd-order closed loops with unit DC gain (continuous, SI)."""
    A = np.zeros((4, 4))
    B = np.zeros((4, 2))
    C = np.zeros((2, 4))
    for i, f in enumerate(f_hz):
        w = 2 * np.pi * f
        A[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = [[0.0, 1.0], [-w * w, -2 * zeta * w]]
        B[2 * i + 1, i] = w * w
        C[i, 2 * i] = 1.0
    return SimpleNamespace(A=A, B=B, C=C, D=np.zeros((2, 2)))


def load_model(path: str | None) -> tuple[Any, str]:
    """The identified LTI model at ``path`` if it exists, else the toy loop; with a description."""
    if path and Path(path).is_file():
        from precomp.ident.lti import LTIModel

        return LTIModel.load(path), path
    return toy_lti(), "toy closed loop (20/25 Hz, zeta 0.7)"


def bench_stage1(args: argparse.Namespace) -> dict[str, Any]:
    """Stage-1 solve time at ``args.points`` points; prints one line per run and a summary. With
    ``args.against_model`` each run also solves with that LTI model right after, and the summary has its median and
    the ratio (its seconds over ``args.model``'s)."""
    from precomp.geometry import load_part
    from precomp.machine import load_machine
    from precomp.optimize.problem import ContourProblem
    from precomp.optimize.stage1 import solve_stage1

    models = [load_model(args.model)] + ([load_model(args.against_model)] if args.against_model else [])
    limits = load_machine().limits
    contour = load_part(args.part, limits=limits).contours[0]
    problem = ContourProblem.create(contour, limits, args.amax, args.vmax, args.tol_um * 1e-6)
    names = " against ".join(f"{name} ({model.A.shape[0]} states)" for model, name in models)
    print(f"stage 1: {args.part} ({contour.length * 1e3:.1f} mm), model: {names}, N = {args.points}")
    walls: list[list[float]] = [[] for _ in models]
    cpus: list[list[float]] = [[] for _ in models]
    results: list[Any] = [None for _ in models]
    for i in range(args.runs):
        for k, (model, name) in enumerate(models):  # interleaved, so that both see the same machine load
            load = os.getloadavg()[0]
            w0, c0 = time.perf_counter(), time.process_time()
            results[k] = result = solve_stage1(problem, model, n_points=args.points)
            walls[k].append(time.perf_counter() - w0)
            cpus[k].append(time.process_time() - c0)
            print(
                f"  run {i + 1} ({name}): {walls[k][-1]:.2f} s wall, {cpus[k][-1]:.2f} s CPU, {result.iterations} "
                f"IPOPT iterations, T = {result.T_s:.4f} s, max deviation {result.max_deviation_m * 1e6:.2f} µm "
                f"(load {load:.1f})"
            )
    summary = {"stage1_wall_s": statistics.median(walls[0]), "stage1_cpu_s": statistics.median(cpus[0])}
    print(
        f"stage 1 seconds at N = {args.points}: {summary['stage1_wall_s']:.2f} (median wall of {args.runs}), "
        f"{summary['stage1_cpu_s']:.2f} CPU; T = {results[0].T_s:.4f} s"
    )
    if len(models) > 1:
        summary["stage1_against_model_wall_s"] = statistics.median(walls[1])
        summary["stage1_against_model_ratio"] = summary["stage1_against_model_wall_s"] / summary["stage1_wall_s"]
        print(
            f"stage 1 with {models[1][1]}: {summary['stage1_against_model_wall_s']:.2f} s (median wall), "
            f"{summary['stage1_against_model_ratio']:.2f}x {models[0][1]}'s; T = {results[1].T_s:.4f} s"
        )
    return summary


def stage2_models(ann_dir: str | None, epochs: int, seed: int = 0) -> tuple[tuple[Any, Any], str]:
    """The shipped per-axis ANNs (``ann_x.pt``, ``ann_y.pt`` in ``ann_dir``) if present, else a stand-in.

    The stand-in has the paper's architecture (200 inputs, 8 hidden layers, 117 322 weights), trained
    for ``epochs`` epochs (seeded: the same network every time) on the toy nonlinear axis
    (``tests/optimize/toy.py``); both axes share it.
    """
    from precomp.ident.ann import AxisModel

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test-only code: tests/optimize/toy.py
    from optimize import toy

    if ann_dir and all((Path(ann_dir) / f"ann_{a}.pt").is_file() for a in "xy"):
        models = tuple(AxisModel.load(Path(ann_dir) / f"ann_{a}.pt", device="cpu") for a in "xy")
        return models, f"{ann_dir}/ann_x.pt, ann_y.pt"
    series = []
    for k in range(12):
        r = toy.excitation(8000, seed=seed + k, amplitude_m=0.01, corner_hz=3.0)
        series.append((r, toy.toy_axis(r)))
    model = AxisModel(epochs=epochs, max_time_s=0, seed=seed, device="cpu", threads=1, progress=False)
    model.fit_series(series)
    rms = model.validation_.get("rms_um", float("nan"))
    return (model, model), f"paper-size MLP, {epochs} epochs on the toy axis (validation RMS {rms:.1f} µm)"


def bench_stage2(args: argparse.Namespace) -> dict[str, Any]:
    """Stage-2 solve time at ``args.samples`` samples (and 400), median of ``args.runs``; prints a summary.

    Target: a rounded 90° corner (``toy.corner_target``, r = 0.5 mm) at ``args.speed_mm_s`` whose sides are
    chosen for M samples at 400 Hz, initial guess
    r⁰ = Ξ̄, μ = ``args.tol_um``, output bounds ``args.amax``/``args.vmax``, the default machine's limits.
    """
    from precomp.optimize.settings import default_settings
    from precomp.optimize.stage2 import Stage2Start, solve_stage2
    from precomp.trajectory import Limits

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test-only code: tests/optimize/toy.py
    from optimize import toy

    models, model_name = stage2_models(args.ann_dir, args.train_epochs, args.seed)
    limits = Limits.from_values([-0.19, 0.19], 1.5, 40.0)
    summary: dict[str, Any] = {}
    for m in sorted({400, args.samples}):
        # corner_target's duration ≈ path / speed + ramp (0.1 s) + 2 dwell (0.2 s): choose the sides for M samples
        speed = args.speed_mm_s * 1e-3
        side = (speed * (m / 400.0 - 0.3) - (0.5 * np.pi - 2) * 5e-4) / 2
        target, alpha = toy.corner_target(side_m=side, speed_m_s=speed, radius_m=5e-4, dwell_s=0.1)
        target, alpha = target[:m], alpha[:m]
        if len(target) < m:
            pad = m - len(target)
            target = np.vstack([target, np.repeat(target[-1:], pad, axis=0)])
            alpha = np.concatenate([alpha, np.repeat(alpha[-1:], pad)])
        print(
            f"stage 2: M = {m}, {side * 1e3:.1f} mm corner (r = 0.5 mm) at {speed * 1e3:.0f} mm/s, models: {model_name}"
        )
        walls, cpus, costs = [], [], []
        for i in range(args.runs):
            load = os.getloadavg()[0]
            w0, c0 = time.perf_counter(), time.process_time()
            problem = toy.target_problem(target, limits, args.amax, args.vmax, args.tol_um * 1e-6)
            start = Stage2Start(target, target.copy(), alpha)
            settings = default_settings() if args.solver is None else default_settings().with_stage2(solver=args.solver)
            res = solve_stage2(problem, models, start, settings, lower_bound=True)  # the diagnostic is timed too
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            walls.append(wall)
            cpus.append(cpu)
            costs.append(res.cost_final)
            print(
                f"  run {i + 1}: {wall:.2f} s wall, {cpu:.2f} s CPU, {res.iterations} iterations, {res.status}, "
                f"predicted L2 {np.sqrt(res.cost_initial / m) * 1e6:.1f} -> {np.sqrt(res.cost_final / m) * 1e6:.2f} µm "
                f"(RMS of ‖γ − Ξ̄‖), max deviation {res.deviation.max() * 1e6:.2f} µm (load {load:.1f})"
            )
        summary[f"stage2_wall_s_{m}"] = statistics.median(walls)
        summary[f"stage2_cpu_s_{m}"] = statistics.median(cpus)
        summary[f"stage2_cost_{m}"] = statistics.median(costs)
        print(
            f"stage 2 seconds at M = {m}: {statistics.median(walls):.2f} (median wall of {args.runs}), "
            f"{statistics.median(cpus):.2f} CPU"
        )
    return summary


# Runs inside the other revision's worktree: its own bench_optimize.main(), with stage 2's predicted costs recorded
# by wrapping its solve_stage2, and its printed medians read back.
_AGAINST_DRIVER = r"""
import contextlib, io, json, re, sys
sys.path.insert(0, "scripts")
import bench_optimize
import precomp.optimize.stage2 as stage2
costs = {}
solve = stage2.solve_stage2
def recorded(*args, **kwargs):
    res = solve(*args, **kwargs)
    costs.setdefault(len(res.r), []).append(res.cost_final)
    return res
stage2.solve_stage2 = recorded
sys.argv = ["bench_optimize.py", *json.loads(sys.argv[1])]
out = io.StringIO()
with contextlib.redirect_stdout(out):
    bench_optimize.main()
text = out.getvalue()
s1 = re.search(r"stage 1 seconds at N = \d+: ([0-9.]+)", text)
s2 = {int(m): float(v) for m, v in re.findall(r"stage 2 seconds at M = (\d+): ([0-9.]+)", text)}
print(json.dumps({"stage1_s": float(s1.group(1)) if s1 else None, "stage2_s": s2,
                  "stage2_cost": {m: sorted(c)[len(c) // 2] for m, c in costs.items()}}))
"""


def run_against(rev: str, argv: list[str]) -> dict[str, Any]:
    """REV's own benchmark with the same arguments, in a temporary worktree of REV (removed afterwards)."""
    repo = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="bench_against_") as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", str(tree), rev], check=True,
                       capture_output=True)  # fmt: skip
        try:
            env = {**os.environ, "PYTHONPATH": str(tree), "OPENBLAS_NUM_THREADS": "1"}
            done = subprocess.run([sys.executable, "-c", _AGAINST_DRIVER, json.dumps(argv)], cwd=tree, env=env,
                                  check=True, capture_output=True, text=True)  # fmt: skip
        finally:
            subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(tree)], capture_output=True)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["stage2_s"] = {int(k): v for k, v in result["stage2_s"].items()}
    result["stage2_cost"] = {int(k): v for k, v in result["stage2_cost"].items()}
    return result


def _ratios(args: argparse.Namespace, this: dict[str, Any], against: dict[str, Any] | None) -> dict[str, Any]:
    """The --json object: this revision's medians and, with --against, REV's and the ratios."""
    out: dict[str, Any] = {}
    if "stage1_wall_s" in this:
        out["stage1"] = {"this_s": this["stage1_wall_s"]}
        if "stage1_against_model_wall_s" in this:
            out["stage1"] |= {
                "against_model_s": this["stage1_against_model_wall_s"],
                "against_model_ratio": this["stage1_against_model_ratio"],
            }
        if against is not None and against.get("stage1_s"):
            out["stage1"] |= {"against_s": against["stage1_s"], "speedup": against["stage1_s"] / this["stage1_wall_s"]}
    m = args.samples
    if f"stage2_wall_s_{m}" in this:
        out["stage2"] = {"this_s": this[f"stage2_wall_s_{m}"], "samples": m}
        if against is not None and m in against["stage2_s"]:
            out["stage2"] |= {
                "against_s": against["stage2_s"][m],
                "speedup": against["stage2_s"][m] / this[f"stage2_wall_s_{m}"],
                "cost_ratio": this[f"stage2_cost_{m}"] / against["stage2_cost"][m],
            }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", choices=["1", "2", "all"], default="all", help="which stage(s) to time")
    parser.add_argument("--samples", type=int, default=1000, help="stage-2 samples M (400 is always timed too)")
    parser.add_argument("--ann-dir", default="models", help="folder with ann_x.pt/ann_y.pt (stand-in if missing)")
    parser.add_argument("--train-epochs", type=int, default=15, help="training epochs of the stand-in ANN")
    parser.add_argument("--seed", type=int, default=0, help="seed of the stand-in ANN's training")
    parser.add_argument("--speed-mm-s", type=float, default=30.0, help="stage-2 target speed, mm/s")
    parser.add_argument("--points", type=int, default=1000, help="stage-1 points N")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--part", default="geometries/letter_r.svg")
    parser.add_argument("--model", default="models/lti.json", help="LTI model JSON (toy loop if missing)")
    parser.add_argument(
        "--against-model",
        metavar="FILE",
        help="also time stage 1 with this LTI model JSON, interleaved, and give the ratio",
    )
    parser.add_argument("--amax", type=float, default=1.0, help="output acceleration limit, m/s²")
    parser.add_argument("--vmax", type=float, default=1.5, help="output velocity limit, m/s")
    parser.add_argument("--tol-um", type=float, default=20.0, help="tolerance μ, µm")
    parser.add_argument("--solver", choices=["ipopt", "sqp"], default=None, help="stage 2's backend (default: TOML)")
    parser.add_argument("--against", metavar="REV", help="also run REV's benchmark (git worktree) and give ratios")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object last")
    args = parser.parse_args()
    summary: dict[str, Any] = {}
    if args.stage in ("1", "all"):
        summary |= bench_stage1(args)
    if args.stage in ("2", "all"):
        summary |= bench_stage2(args)
    against = None
    if args.against:
        shared = ["--stage", args.stage, "--samples", str(args.samples), "--points", str(args.points), "--runs",
                  str(args.runs), "--part", args.part, "--model", args.model, "--ann-dir", args.ann_dir,
                  "--amax", str(args.amax), "--vmax", str(args.vmax), "--tol-um", str(args.tol_um)]  # fmt: skip
        print(f"running {args.against}'s benchmark in a temporary worktree ...", flush=True)
        against = run_against(args.against, shared)
    result = _ratios(args, summary, against)
    for stage, r in result.items():
        if "speedup" in r:
            extra = f", cost ratio {r['cost_ratio']:.4f}" if "cost_ratio" in r else ""
            print(f"{stage}: {r['this_s']:.2f} s here, {r['against_s']:.2f} s at {args.against}: "
                  f"{r['speedup']:.2f}x{extra}")  # fmt: skip
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
