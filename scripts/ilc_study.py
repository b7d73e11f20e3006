"""Why the model-based ILC update does not transfer: noise against systematic error, one update at a time.

Usage:
  python scripts/ilc_study.py transfer PART --amax A [--seeds 10] [--update resolve|gn|lti] [options]

``transfer``: the part's first try r_0 (optimize_contour, cached in ``--cache``) is run with ``--seeds`` seeds
(from 1000: the floor's); the mean output ȳ_0 is nearly noise-free (noise floor/√S), so its contour error is the
first try's *systematic* error. One update is made from ȳ_0 (as if the mean of S trials had been measured); the
updated reference r_1 is run on S fresh seeds (from 2000) and ȳ_1's systematic error is compared with the error
the update predicted. ``--rounds R`` repeats the update R times (each round on its own fresh seeds).

Updates (``--update``): ``resolve`` (stage 2 re-solved through the corrected ANNs, precomp.optimize.ilc.AnnILC, with
the stage-2 settings given by ``--solver`` / ``--aim-band`` / ``--smooth``), ``gn`` (the direct Gauss-Newton step
on the reference through the ANNs' Jacobian, precomp.optimize.ilc.GaussNewtonILC) and ``lti`` (the lifted LTI
ILC). Seeded and deterministic; prints one JSON object (µm).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from precomp.cli._common import resolve_part
from precomp.geometry import load_part
from precomp.ident.bundle import ModelBundle
from precomp.metrics import closest, l1_l2_linf
from precomp.optimize.ilc import RefineSettings, refine_settings
from precomp.optimize.pipeline import optimize_contour
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import default_settings
from precomp.optimize.stage2 import predict
from precomp.trajectory import Trajectory
from precomp.workflows.refine import stage2_start, updater


def _um(m) -> list[float]:  # noqa: ANN001
    return [round(m.l1_m * 1e6, 3), round(m.l2_m * 1e6, 3), round(m.linf_m * 1e6, 3)]


def _first_try(problem: ContourProblem, models: ModelBundle, cache: Path, name: str, amax: float) -> np.ndarray:
    path = cache / f"{name}_a{amax:g}_r0.npy"
    if path.is_file():
        return np.load(path)
    cache.mkdir(parents=True, exist_ok=True)
    r0 = optimize_contour(problem, models).reference.r
    np.save(path, r0)
    return r0


def _runs(machine, r: np.ndarray, rate: float, seeds: list[int]) -> np.ndarray:  # noqa: ANN001
    return np.stack([machine.run(Trajectory(r, rate_hz=rate), seed=s).measured for s in seeds])


def _stats(outputs: np.ndarray, contour) -> dict:  # noqa: ANN001
    """The mean output's contour error (systematic), each run's (mean over runs) and the floor, µm."""
    mean = outputs.mean(axis=0)
    on = contour.at(closest(mean, contour).progress_m)
    each = [l1_l2_linf(y, contour) for y in outputs]
    fl = [l1_l2_linf(on + (y - mean), contour) for y in outputs]
    avg = lambda ms: [round(float(np.mean([getattr(m, k) for m in ms])) * 1e6, 3) for k in ("l1_m", "l2_m", "linf_m")]  # noqa: E731
    return {"systematic": _um(l1_l2_linf(mean, contour)), "per_run_mean": avg(each), "floor": avg(fl)}


def _loop(args, problem, machine, models, r0, settings, optimizer, method, name) -> int:  # noqa: ANN001
    """precomp refine's loop (precomp.workflows.refine.refine, seed 0), the first try taken from the cache."""
    from types import SimpleNamespace

    from precomp.workflows import refine as wf

    first = SimpleNamespace(reference=Trajectory(r0, rate_hz=problem.rate_hz), message="ok")
    wf.optimize_contour = lambda *a, **k: first  # the first try is deterministic: optimize_contour's, cached
    res = wf.refine(problem, machine, models, args.trials, method, 0, settings, optimizer, part=name)
    out = res.to_json()
    # the final reference on 10 more seeds: its mean single-run error and the systematic part (the final run's own
    # seed is one draw of these)
    outs = _runs(machine, res.final_reference.r, problem.rate_hz, list(range(5000, 5000 + args.seeds)))
    out["final_on_seeds"] = _stats(outs, problem.contour)
    out["details"] = [{k: t[k] for k in ("trial", "alpha", "note", "update_s", "predicted_next")} for t in res.details()["trials"]]
    print(json.dumps({"part": name, "a_max": args.amax, "method": method, "update": args.update,
                      "ilc": settings.ilc.__dict__ if method == "ann" else settings.lti.__dict__, **out}))  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    """Parse, run the study, print JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["transfer", "loop"])
    p.add_argument("--trials", type=int, default=3, help="loop: trials (as precomp refine --trials)")
    p.add_argument("part")
    p.add_argument("--amax", type=float, required=True)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--update", choices=["resolve", "gn", "lti"], default="resolve")
    p.add_argument("--solver", choices=["ipopt", "sqp"])
    p.add_argument("--aim-band", type=float)
    p.add_argument("--smooth", type=float)
    p.add_argument("--max-iter", type=int)
    p.add_argument("--lowpass", type=float, help="[ilc] / [lti] lowpass_hz")
    p.add_argument("--step", type=float, help="[ilc] / [lti] step")
    p.add_argument("--ilc", action="append", default=[], metavar="KEY=VALUE", help="other [ilc] keys")
    p.add_argument("--cache", default="/tmp/precomp_ilc_study")
    p.add_argument("--save", metavar="FILE.npz", help="write the references and mean outputs of every round")
    p.add_argument("--gn-target", choices=["contour", "time_law"], default="contour")
    args = p.parse_args(argv)
    import precomp.optimize.ilc as _ilc

    _ilc._GN_TARGET = args.gn_target

    machine, models = ModelBundle.load_with_machine(None, None)
    part = load_part(resolve_part(args.part), limits=machine.limits)
    contour = part.contours[0]
    problem = ContourProblem.create(contour, machine.limits, args.amax, None, None, models.rate_hz)
    rate = problem.rate_hz
    r0 = _first_try(problem, models, Path(args.cache), part.name, args.amax)

    s2 = {k: v for k, v in (("solver", args.solver), ("aim_band_fraction", args.aim_band),
                            ("smooth_weight", args.smooth), ("max_iter", args.max_iter)) if v is not None}  # fmt: skip
    optimizer = default_settings().with_stage2(**s2) if s2 else default_settings()
    settings: RefineSettings = refine_settings()
    kinds = {"update": str, "memory": int, "lowpass_order": int}
    extra = {k: kinds.get(k, float)(v) for k, v in (kv.split("=", 1) for kv in args.ilc)}
    table = "lti" if args.update == "lti" else "ilc"
    changes = {**extra, **({"lowpass_hz": args.lowpass} if args.lowpass is not None else {}),
               **({"step": args.step} if args.step is not None else {})}  # fmt: skip
    if table == "ilc":
        changes = {"update": "gauss_newton" if args.update == "gn" else "stage2", **changes}
    if changes:
        settings = settings.with_lti(**changes) if table == "lti" else settings.with_ilc(**changes)
    method = "lti" if args.update == "lti" else "ann"
    start = stage2_start(problem, models, optimizer, r0.shape[0])
    ilc = updater(method, problem, models, start, settings, optimizer)

    if args.what == "loop":
        return _loop(args, problem, machine, models, r0, settings, optimizer, method, part.name)
    seeds = list(range(1000, 1000 + args.seeds))
    outs = _runs(machine, r0, rate, seeds)
    rounds = [{"round": 0, **_stats(outs, contour), "ann_predicted": _um(l1_l2_linf(predict(models.sequence_models, r0), contour))}]
    refs, means = [r0], [outs.mean(axis=0)]
    for k in range(1, args.rounds + 1):
        t0 = time.perf_counter()
        step = ilc.update(refs, means)
        secs = time.perf_counter() - t0
        r = step.r
        outs = _runs(machine, r, rate, list(range(1000 + 1000 * k, 1000 + 1000 * k + args.seeds)))
        y_mean = outs.mean(axis=0)
        # transfer: the measured change of the mean output against the change the update predicted
        d_meas = y_mean - means[-1]
        d_pred = step.predicted - means[-1]  # γ(r_k) + b − ȳ_{k−1} (resolve, gn); G Δr (lti)
        rel = float(np.linalg.norm(d_meas - d_pred) / max(np.linalg.norm(d_pred), 1e-30))
        rounds.append({
            "round": k, "update_s": round(secs, 1), "alpha": step.alpha, "note": step.note,
            "predicted": _um(l1_l2_linf(step.predicted, contour)), **_stats(outs, contour),
            "dr_rms_um": round(float(np.sqrt(np.mean((r - refs[-1]) ** 2))) * 1e6, 3),
            "dr_max_um": round(float(np.max(np.abs(r - refs[-1]))) * 1e6, 3),
            "change_error_rel": round(rel, 3),
            "change_rms_um": round(float(np.sqrt(np.mean(d_pred**2))) * 1e6, 3),
        })  # fmt: skip
        refs.append(r)
        means.append(y_mean)
    if args.save:
        np.savez(args.save, refs=np.stack(refs), means=np.stack(means), r0=r0)
    print(json.dumps({"part": part.name, "a_max": args.amax, "seeds": args.seeds, "update": args.update,
                      "stage2": s2, "ilc": changes, "rounds": rounds}))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
