"""Refining one contour with trial runs (iterative learning control), and the floor that no reference can beat.

:func:`refine` is the call behind ``precomp refine`` on a machine precomp can run: it optimizes the contour
(:func:`precomp.optimize.pipeline.optimize_contour`, the first try), measures the floor and the same-time baseline,
then plays K trials, updating the reference after each (:mod:`precomp.optimize.ilc`), and plays the last reference
once more on a fresh seed. Seeds: the baseline and trial 1 run with ``seed0`` (as ``precomp optimize --run
--seed``), trial k with ``seed0 + k − 1``, the final run with ``seed0 + K``; the floor with ``refine.toml [floor]``'s
own seeds. Trial k plays r_{k−1}; r_0 is the first try. Every run is played as an :class:`Approach` program
(``refine.toml [approach]``): a travel move to the contour's start from a little way back along each axis's first
move and a dwell, then the reference; what is measured is the contour's samples.

:func:`floor`: the contour error that run-to-run variation alone leaves for a reference. The reference is run with
S seeds; each run's output minus the mean output is that run's variation, which is added to the mean output's
nearest contour point; L1 / L2 / L∞ of these S "perfect but noisy" outputs against the contour are averaged over
the seeds. (The deviation from a mean of S runs is √((S−1)/S) of the deviation from the true mean: with 10 seeds
the floor is about 5 % low, so "× floor" is conservative.)

The external path (:func:`start_external`, :func:`next_reference`): the same loop on a machine precomp cannot
drive, its state in a folder (:class:`StateFolder`): each call writes the next reference to play and takes the
imported log (MCAP) of the trial just played, refused if it was run on another machine or is not of the
reference written for that trial.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from precomp._files import atomic_write, write_json
from precomp.errors import PrecompError
from precomp.geometry import Contour
from precomp.ident.bundle import ModelBundle
from precomp.job import Program, assemble, assert_program_within_limits
from precomp.logs import Run, log_config, read_run
from precomp.metrics import ContourMetrics, closest, l1_l2_linf
from precomp.optimize.ilc import (
    METHODS,
    AnnILC,
    ApproachSettings,
    LiftedILC,
    RefineSettings,
    Update,
    refine_settings,
)
from precomp.optimize.pipeline import ContourResult, optimize_contour
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import OptimizerSettings, default_settings
from precomp.optimize.stage1 import Stage1Error, solve_stage1
from precomp.optimize.stage2 import Stage2Start
from precomp.trajectory import Limits, Trajectory, baseline, check_limits
from precomp.trajectory import load as load_trajectory
from precomp.trajectory import save as save_trajectory

Progress = Callable[[str], None]
STATE_FORMAT = "precomp.refine/1"


# --------------------------------------------------------------------------- the floor


def floor(machine: Any, reference: Trajectory | Program, contour: Contour, seeds: Sequence[int]) -> ContourMetrics:
    """The run-to-run floor of ``reference`` on ``machine`` (m): L1 / L2 / L∞ of each seed's output minus the mean
    output, put back on the mean output's nearest contour point, averaged over ``seeds`` (at least 2). A
    :class:`~precomp.job.Program` is played whole and measured on its contour's samples."""
    if len(seeds) < 2:
        raise PrecompError(f"floor: need at least 2 seeds, got {len(seeds)}")
    if isinstance(reference, Program):
        outputs = np.stack([play(machine, reference, int(s)) for s in seeds])
        traced = reference.piece(reference.contour_segments[0])
    else:
        outputs = np.stack([machine.run(reference, seed=int(s)).measured for s in seeds])
        traced = reference
    mean = outputs.mean(axis=0)
    on_contour = contour.at(closest(mean, contour).progress_m)
    each = [l1_l2_linf(on_contour + (y - mean), contour) for y in outputs]
    return ContourMetrics(
        l1_m=float(np.mean([m.l1_m for m in each])),
        l2_m=float(np.mean([m.l2_m for m in each])),
        linf_m=float(np.mean([m.linf_m for m in each])),
        time_s=traced.duration_s,
    )


def floor_seeds(settings: RefineSettings | None = None, count: int | None = None) -> list[int]:
    """The floor's seeds: ``count`` (default ``[floor] seeds``) from ``[floor] first_seed``."""
    cfg = (settings or refine_settings()).floor
    return list(range(cfg.first_seed, cfg.first_seed + (cfg.seeds if count is None else count)))


# --------------------------------------------------------------------------- the approach

# An axis first moves where its target leaves the start by more than this, m (above rounding and an encoder's
# resolution, below any feature of a part).
FIRST_MOVE_M = 1e-6


def first_move_direction(target_m: np.ndarray) -> tuple[float, ...]:
    """Per axis −1, 0 or +1: the sign of the target's (N × axes, m) first move away from its first sample by more
    than :data:`FIRST_MOVE_M`; 0 for an axis that never moves so far."""
    away = np.abs(target_m - target_m[0]) > FIRST_MOVE_M
    out = []
    for a in range(target_m.shape[1]):
        moved = np.flatnonzero(away[:, a])
        out.append(float(np.sign(target_m[moved[0], a] - target_m[0, a])) if moved.size else 0.0)
    return tuple(out)


@dataclass(frozen=True)
class Approach:
    """How each run of a refinement is played: a program that starts ``distance_m`` (m) back along ``direction``
    (per axis −1, 0 or +1, the axis's first move) from the reference's first sample, comes to it by a travel move
    at ``v_max_m_s`` / ``a_max_m_s2`` (the part's) and dwells ``dwell_s`` (s) there, then plays the reference.
    Why: arriving that way loads each axis's friction the way it starts, where a start from rest scatters from
    run to run (refine.toml [approach]). ``distance_m`` 0 (or no axis that moves) plays the reference alone."""

    distance_m: float
    dwell_s: float
    direction: tuple[float, ...]
    v_max_m_s: float
    a_max_m_s2: float

    @classmethod
    def for_problem(cls, problem: ContourProblem, target_m: np.ndarray, settings: ApproachSettings) -> Approach:
        """The approach to ``problem``'s contour, whose stage-2 target is ``target_m`` (N × axes, m)."""
        return cls(settings.distance_m, settings.dwell_s, first_move_direction(target_m), problem.v_max_scalar,
                   problem.a_max_scalar)  # fmt: skip

    def program(self, reference: Trajectory, limits: Limits, check: bool = True) -> Program:
        """``reference`` as played; with ``check`` it must pass ``limits`` at every sample, approach included
        (:class:`~precomp.errors.LimitViolation` names where and by how much)."""
        start = None
        if self.distance_m > 0 and any(self.direction):
            start = reference.r[0] - np.asarray(self.direction) * self.distance_m
        program = assemble([reference], limits, self.v_max_m_s, self.a_max_m_s2, dwell_s=self.dwell_s,
                           check=False, start_m=start)  # fmt: skip
        if check:
            assert_program_within_limits(program, limits)
        return program

    def to_json(self) -> dict[str, Any]:
        """The state file's ``approach``."""
        return {"distance_m": self.distance_m, "dwell_s": self.dwell_s, "direction": list(self.direction),
                "v_max_m_s": self.v_max_m_s, "a_max_m_s2": self.a_max_m_s2}  # fmt: skip

    @classmethod
    def from_json(cls, item: dict[str, Any] | None) -> Approach:
        """The approach of a state file (a state written before approaches existed: none)."""
        if item is None:
            return cls(0.0, 0.0, (), 1.0, 1.0)
        return cls(float(item["distance_m"]), float(item["dwell_s"]), tuple(float(d) for d in item["direction"]),
                   float(item["v_max_m_s"]), float(item["a_max_m_s2"]))  # fmt: skip


def contour_samples(program: Program, samples: np.ndarray) -> np.ndarray:
    """The rows of ``samples`` (one per sample of ``program``) that belong to its (one) contour."""
    segment = program.contour_segments[0]
    if samples.shape[0] != program.trajectory.n:
        raise PrecompError(f"refine: {samples.shape[0]} samples for a program of {program.trajectory.n}")
    return samples[segment.start : segment.stop]


def play(machine: Any, program: Program, seed: int) -> np.ndarray:
    """Run ``program`` on ``machine`` with ``seed``; the output of its contour's samples (N × axes, m)."""
    return contour_samples(program, machine.run(program.trajectory, seed=seed).measured)


# --------------------------------------------------------------------------- results


#: a floor below this (m) is none: the machine repeats itself exactly (a simulated one without run-to-run variation:
#: its floor is float64 round-off, ~1e-18 m), and "× floor" means nothing there
FLOOR_RESOLUTION_M = 1e-9


def times_floor(measured: ContourMetrics, fl: ContourMetrics) -> dict[str, float | None]:
    """measured / floor in L1, L2, L∞; None where the floor is below ``FLOOR_RESOLUTION_M`` (no run-to-run
    variation to compare with)."""

    def ratio(m: float, f: float) -> float | None:
        return m / f if f >= FLOOR_RESOLUTION_M else None

    return {"l1": ratio(measured.l1_m, fl.l1_m), "l2": ratio(measured.l2_m, fl.l2_m),
            "linf": ratio(measured.linf_m, fl.linf_m)}  # fmt: skip


@dataclass
class Trial:
    """One trial: ``reference`` (r_{k−1}) played with ``seed``, its measured metrics, and the update that followed
    (α: the least share of the proposed step kept at any sample, 1 the whole step everywhere; ``note`` says where
    and why less)."""

    trial: int
    seed: int
    reference: Trajectory
    measured: ContourMetrics
    within_tolerance: bool
    alpha: float = 1.0
    note: str = ""
    update_s: float = 0.0
    predicted_next: ContourMetrics | None = None


@dataclass
class RefineResult:
    """A refined contour: the floor, the same-time baseline, each trial, the final run (the last reference on a
    fresh seed), the final reference and the final program (that reference with its :class:`Approach`, as played).
    Metrics in m."""

    part: str
    contour: str
    method: str
    tol_m: float
    floor: ContourMetrics
    baseline: ContourMetrics
    first_try: ContourResult
    trials: list[Trial]
    final: ContourMetrics
    final_reference: Trajectory
    final_seed: int
    final_program: Program
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """``{"floor", "baseline", "trials": [{"trial", "measured", "improvement_pct"}], "final": {"measured",
        "improvement_pct", "x_floor": {"l2", "linf"}}}`` (µm, %; ``x_floor`` null on a machine without run-to-run
        variation)."""
        x = times_floor(self.final, self.floor)
        return {
            "floor": self.floor.norms_um(),
            "baseline": self.baseline.norms_um(),
            "trials": [
                {
                    "trial": t.trial,
                    "measured": t.measured.norms_um(),
                    "improvement_pct": t.measured.improvement_pct(self.baseline),
                }
                for t in self.trials
            ],
            "final": {
                "measured": self.final.norms_um(),
                "improvement_pct": self.final.improvement_pct(self.baseline),
                "x_floor": {"l2": x["l2"], "linf": x["linf"]},
            },
        }

    def details(self) -> dict[str, Any]:
        """What :meth:`to_json` leaves out: part, method, seeds, each update's step share and note, time."""
        return {
            "part": self.part,
            "contour": self.contour,
            "method": self.method,
            "tol_um": self.tol_m * 1e6,
            "time_s": self.final_reference.duration_s,
            "final_seed": self.final_seed,
            "approach_s": self.final_program.contour_segments[0].start / self.final_program.rate_hz,
            "trials": [
                {
                    "trial": t.trial,
                    "seed": t.seed,
                    "alpha": t.alpha,
                    "note": t.note,
                    "update_s": t.update_s,
                    "predicted_next": None if t.predicted_next is None else t.predicted_next.norms_um(),
                }
                for t in self.trials
            ],
            "notes": self.notes,
        }


# --------------------------------------------------------------------------- the loop


def stage2_start(problem: ContourProblem, models: ModelBundle, settings: OptimizerSettings, n: int) -> Stage2Start:
    """Stage 2's target and tangent angles for ``problem`` (stage 1 solved again: deterministic, the first try's
    own time law), checked to have the first try's ``n`` samples."""
    try:
        s1 = solve_stage1(problem, models.lti, settings)
    except Stage1Error as exc:
        if exc.result is None:
            raise
        s1 = exc.result
    start = Stage2Start.from_stage1(problem, s1)
    if start.target.shape[0] != n:
        raise PrecompError(f"refine: stage 1 gave {start.target.shape[0]} samples again, the first try has {n}")
    return start


def updater(
    method: str,
    problem: ContourProblem,
    models: ModelBundle,
    start: Stage2Start,
    settings: RefineSettings,
    optimizer: OptimizerSettings,
) -> AnnILC | LiftedILC:
    """The ILC update of ``method`` ("ann": model-based, "lti": lifted norm-optimal on the LTI model)."""
    if method == "ann":
        return AnnILC(problem, models.sequence_models, start, settings, optimizer)
    if method == "lti":
        return LiftedILC(problem, models.lti, start.target.shape[0], settings)
    raise PrecompError(f"refine: the method is one of {', '.join(METHODS)}, got {method!r}", option="method")


def _measure(machine: Any, program: Program, contour: Contour, seed: int) -> tuple[np.ndarray, ContourMetrics]:
    """Play ``program`` and measure its contour's output: (output N × axes m, its contour error)."""
    out = play(machine, program, seed)
    return out, l1_l2_linf(Trajectory(out, rate_hz=program.rate_hz), contour)


def refine(
    problem: ContourProblem,
    machine: Any,
    models: ModelBundle,
    trials: int,
    method: str = "ann",
    seed0: int = 0,
    settings: RefineSettings | None = None,
    optimizer: OptimizerSettings | None = None,
    progress: Progress | None = None,
    part: str = "",
) -> RefineResult:
    """Optimize ``problem``'s contour, then refine its reference over ``trials`` runs on ``machine`` (module doc)."""
    import time

    if trials < 1:
        raise PrecompError(f"refine: need at least 1 trial, got {trials}", option="trials")
    settings = settings or refine_settings()
    optimizer = optimizer or default_settings()
    say = progress or (lambda _m: None)
    contour, rate = problem.contour, problem.rate_hz
    first = optimize_contour(problem, models, optimizer, progress)
    r0 = first.reference
    start = stage2_start(problem, models, optimizer, r0.n)
    ilc = updater(method, problem, models, start, settings, optimizer)
    approach = Approach.for_problem(problem, start.target, settings.approach)
    say("measuring the floor and the baseline")
    fl = floor(machine, approach.program(r0, machine.limits), contour, floor_seeds(settings))
    # the same-time baseline is played as it is, as by `precomp optimize --run`: its constant progress speed turns
    # sharp corners with more than the machine's acceleration, which the machine's setpoint limiter clips
    same_time = baseline(contour, r0.duration_s, rate)
    _, base = _measure(machine, approach.program(same_time, machine.limits, check=False), contour, seed0)
    refs, outs, records = [r0.r.copy()], [], []
    for k in range(1, trials + 1):
        ref = Trajectory(refs[-1], rate_hz=rate, meta={**r0.meta, "method": f"precomp refine ({method})", "trial": k})
        y, measured = _measure(machine, approach.program(ref, machine.limits), contour, seed0 + k - 1)
        outs.append(y)
        say(f"trial {k}: measured L2 {measured.l2_m * 1e6:.2f} µm, L∞ {measured.linf_m * 1e6:.2f} µm; updating")
        t0 = time.perf_counter()
        step: Update = ilc.update(refs, outs, progress)
        pred = l1_l2_linf(Trajectory(step.predicted, rate_hz=rate), contour)
        records.append(
            Trial(
                k,
                seed0 + k - 1,
                ref,
                measured,
                measured.linf_m <= problem.tol_m,
                step.alpha,
                step.note,
                time.perf_counter() - t0,
                pred,
            )  # fmt: skip
        )
        refs.append(step.r)
    final_ref = Trajectory(refs[-1], rate_hz=rate, meta={**r0.meta, "method": f"precomp refine ({method})",
                                                          "trials": trials})  # fmt: skip
    final_program = approach.program(final_ref, machine.limits)
    _, final = _measure(machine, final_program, contour, seed0 + trials)
    return RefineResult(
        part, contour.name, method, problem.tol_m, fl, base, first, records, final, final_ref, seed0 + trials,
        final_program, [first.message] if first.message != "ok" else [],
    )  # fmt: skip


# --------------------------------------------------------------------------- the external path


def part_hash(contour: Contour) -> str:
    """A hash of the contour's points (m, float64): the state folder's part."""
    return hashlib.sha256(np.ascontiguousarray(contour.points, dtype=float).tobytes()).hexdigest()[:16]


@dataclass
class StateFolder:
    """The external loop's folder: ``state.json`` (the problem, the machine, the approach, the trials so far),
    ``start.npz`` (stage 2's target and tangent angles), ``ref_NNN.npz`` (the reference of trial NNN, trial 1 the
    first try), ``trial_NNN.mcap`` (that trial's imported log) and ``next.csv`` (``t_s,x_m,y_m``: what to play
    next, the pending trial's reference with its approach before it)."""

    path: Path

    @property
    def state_file(self) -> Path:
        """``state.json``."""
        return self.path / "state.json"

    def ref(self, k: int) -> Path:
        """Trial k's reference, ``ref_kkk.npz``."""
        return self.path / f"ref_{k:03d}.npz"

    def log(self, k: int) -> Path:
        """Trial k's log, ``trial_kkk.mcap``."""
        return self.path / f"trial_{k:03d}.mcap"

    @property
    def next_csv(self) -> Path:
        """``next.csv``: the reference to play next."""
        return self.path / "next.csv"

    def read(self) -> dict[str, Any]:
        """The state; a folder without one is an error."""
        if not self.state_file.is_file():
            raise PrecompError(f"{self.path}: no refine state here (start it with a call without --trial-log)")
        state = json.loads(self.state_file.read_text(encoding="utf-8"))
        if state.get("format") != STATE_FORMAT:
            raise PrecompError(f"{self.state_file}: not a {STATE_FORMAT} state")
        return state

    def write_reference(self, k: int, ref: Trajectory, played: Trajectory) -> None:
        """Trial k's reference as ``ref_kkk.npz``, and as it is played (its approach first) as ``next.csv``."""
        save_trajectory(ref, self.ref(k))
        save_trajectory(played, self.next_csv)


def _check_log(run: Run, written: Trajectory, state: dict[str, Any], path: Path, k: int) -> None:
    """Refuse a log of another machine, or whose reference is not what trial k played (``written``, its approach
    included), sample by sample."""
    digest = run.meta.get("preset_hash")
    if digest is not None and digest != state["machine_hash"]:
        raise PrecompError(
            f"{path}: was run on machine {run.meta.get('machine', '?')} ({digest}), not {state['machine']} "
            f"({state['machine_hash']}) that this refinement is for"
        )
    allowed = log_config().plan_import.reference_match_um * 1e-6
    got = run.reference.r
    if got.shape != written.r.shape:
        raise PrecompError(
            f"{path}: its reference has {got.shape[0]} samples × {got.shape[1]} axes, trial {k}'s "
            f"({written.n} × {written.r.shape[1]}) is another; is it the log of {state['part']} trial {k}?"
        )
    dev = np.abs(got - written.r)
    if float(dev.max()) > allowed:
        i, a = np.unravel_index(int(np.argmax(dev)), dev.shape)
        raise PrecompError(
            f"{path}: its reference differs from trial {k}'s by up to {dev[i, a] * 1e6:.1f} µm (sample {i}, axis "
            f"{written.axes[a]}; allowed {allowed * 1e6:.3g} µm): not the log of {state['part']} trial {k}"
        )


def start_external(
    folder: str | Path,
    problem: ContourProblem,
    machine: Any,
    models: ModelBundle,
    method: str = "ann",
    optimizer: OptimizerSettings | None = None,
    progress: Progress | None = None,
    part: str = "",
    settings: RefineSettings | None = None,
) -> Path:
    """Begin an external refinement in ``folder``: the first try as trial 1's reference; returns ``next.csv``."""
    sf = StateFolder(Path(folder))
    if sf.state_file.exists():
        raise PrecompError(f"{sf.path}: a refinement is already under way here; pass --trial-log, or use a new folder")
    if method not in METHODS:
        raise PrecompError(f"refine: the method is one of {', '.join(METHODS)}, got {method!r}", option="method")
    optimizer = optimizer or default_settings()
    first = optimize_contour(problem, models, optimizer, progress)
    start = stage2_start(problem, models, optimizer, first.reference.n)
    sf.path.mkdir(parents=True, exist_ok=True)
    with atomic_write(sf.path / "start.npz", "wb") as fh:
        np.savez(fh, target=start.target, alpha=start.alpha)
    approach = Approach.for_problem(problem, start.target, (settings or refine_settings()).approach)
    sf.write_reference(1, first.reference, approach.program(first.reference, machine.limits).trajectory)
    state = {
        "format": STATE_FORMAT,
        "part": part or problem.contour.name,
        "contour": problem.contour.name,
        "part_hash": part_hash(problem.contour),
        "a_max_m_s2": problem.a_max_scalar,
        "v_max_m_s": problem.v_max_scalar,
        "tol_m": problem.tol_m,
        "method": method,
        "machine": machine.name,
        "machine_hash": machine.preset_hash,
        "models": str(models.folder),
        "approach": approach.to_json(),
        "pending": 1,
        "trials": [],
    }
    write_json(sf.state_file, state)
    return sf.next_csv


def next_reference(
    folder: str | Path,
    trial_log: str | Path,
    problem: ContourProblem,
    machine: Any,
    models: ModelBundle,
    settings: RefineSettings | None = None,
    optimizer: OptimizerSettings | None = None,
    progress: Progress | None = None,
) -> tuple[dict[str, Any], Path]:
    """Take the log of the pending trial, check it, update, write the next reference; returns (that trial's record
    ``{"trial", "measured", "alpha", "note"}``, ``next.csv``)."""
    sf = StateFolder(Path(folder))
    state = sf.read()
    if state["part_hash"] != part_hash(problem.contour):
        raise PrecompError(
            f"{sf.path}: this refinement is of {state['part']} ({state['contour']}), not of this part (or not "
            "placed at the same --origin)"
        )
    if state["machine_hash"] != machine.preset_hash:
        raise PrecompError(f"{sf.path}: this refinement is for machine {state['machine']}, not {machine.name}")
    k = int(state["pending"])
    log_path = Path(trial_log)
    run = read_run(log_path)
    approach = Approach.from_json(state.get("approach"))
    written = [load_trajectory(sf.ref(j)) for j in range(1, k + 1)]
    played = [approach.program(ref, machine.limits, check=False) for ref in written]
    _check_log(run, played[-1].trajectory, state, log_path, k)
    if log_path.resolve() != sf.log(k).resolve():
        with atomic_write(sf.log(k), "wb") as fh:
            fh.write(log_path.read_bytes())
    refs = [ref.r for ref in written]
    logs = [read_run(sf.log(j)).measured for j in range(1, k)] + [run.measured]  # trial k's: read above
    outs = [contour_samples(p, y) for p, y in zip(played, logs, strict=True)]
    with np.load(sf.path / "start.npz") as z:
        start = Stage2Start(z["target"], refs[-1], z["alpha"])
    ilc = updater(
        state["method"], problem, models, start, settings or refine_settings(), optimizer or default_settings()
    )
    step = ilc.update(refs, outs, progress)
    measured = l1_l2_linf(Trajectory(outs[-1], rate_hz=problem.rate_hz), problem.contour)
    record = {"trial": k, "measured": measured.norms_um(), "alpha": step.alpha, "note": step.note}
    nxt = Trajectory(
        step.r, rate_hz=problem.rate_hz, meta={"method": f"precomp refine ({state['method']})", "trial": k + 1}
    )
    broken = check_limits(nxt, problem.limits)  # backtrack() guarantees none; a last check before writing
    if broken:
        raise PrecompError(f"refine: the next reference breaks the machine's limits ({broken[0].describe()})")
    sf.write_reference(k + 1, nxt, approach.program(nxt, machine.limits).trajectory)
    state["trials"].append(record)
    state["pending"] = k + 1
    write_json(sf.state_file, state)
    return record, sf.next_csv
