"""What runs a reference: the machine interface, machine files, the simulated machines, parallel runs.

``load_machine(NAME|FILE.toml)`` builds the machine a machine file describes (``[machine] kind``: a simulated
one, or ``external``, a real machine precomp only describes); ``run_many`` runs many (reference, seed) pairs on
worker processes.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp._workers import worker_pool
from precomp.errors import PrecompError
from precomp.machine.base import Machine
from precomp.machine.external import ExternalMachine
from precomp.machine.presets import DEFAULT_PRESET, KINDS, check_preset, load_preset, preset_hash

if TYPE_CHECKING:
    from precomp.logs import Run
    from precomp.machine.simulated_stage import SimulatedStage
    from precomp.trajectory import Trajectory

__all__ = ["DEFAULT_PRESET", "ExternalMachine", "Machine", "SimulatedStage", "load_machine", "run_many", "setpoints"]


# The simulated machines are imported where they are built: their kernels import numba, which takes seconds.


def __getattr__(name: str) -> Any:
    if name == "SimulatedStage":
        from precomp.machine.simulated_stage import SimulatedStage

        return SimulatedStage
    raise AttributeError(name)


def load_machine(preset_name_or_path: str | Path | dict[str, Any] = DEFAULT_PRESET) -> Machine:
    """The machine described by a bundled machine name, a TOML path or an already-parsed machine dict."""
    if isinstance(preset_name_or_path, dict):
        preset = preset_name_or_path
        check_preset(preset)
    else:
        preset = load_preset(preset_name_or_path)
    kind = preset["machine"]["kind"]
    try:
        if kind == "simulated_stage":
            from precomp.machine.simulated_stage import SimulatedStage

            return SimulatedStage(preset)
        if kind == "feed_drive":
            from precomp.machine.feed_drive import FeedDrive

            return FeedDrive(preset)
        if kind == "external":
            return ExternalMachine(preset)
    except (KeyError, TypeError, ValueError, IndexError) as exc:  # a simulated kind's own tables, checked as built
        detail = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
        raise PrecompError(f"machine {preset['machine']['name']}: not a valid {kind} description ({detail})") from None
    raise PrecompError(f"machine kind {kind!r} is not supported (known: {', '.join(KINDS)})")


_CACHE: dict[str, Machine] = {}


def _run_one(preset: dict[str, Any], reference: Trajectory, seed: int) -> Run:
    """Worker side of :func:`run_many`: one machine per preset per process, reused."""
    key = preset_hash(preset)
    if key not in _CACHE:
        _CACHE[key] = load_machine(preset)
    return _CACHE[key].run(reference, seed)


def run_many(machine: Machine, references: Sequence[Trajectory], seeds: Sequence[int], workers: int = 1) -> list[Run]:
    """Run ``references[i]`` with ``seeds[i]`` on ``machine``; ``workers`` > 1 uses that many processes.

    Results come back in the order of ``references``; the same seeds give the same runs whatever the
    number of workers.
    """
    if len(references) != len(seeds):
        raise PrecompError(f"run_many: {len(references)} references but {len(seeds)} seeds")
    if workers <= 1 or len(references) <= 1:
        return [machine.run(ref, int(seed)) for ref, seed in zip(references, seeds, strict=True)]

    with worker_pool(min(workers, len(references))) as pool:
        futures = [
            pool.submit(_run_one, machine.preset, ref, int(seed)) for ref, seed in zip(references, seeds, strict=True)
        ]
        return [f.result() for f in futures]


_LIMITER_MACHINES: dict[str, Any] = {}


def setpoints(run: Run) -> np.ndarray:
    """What the closed loop received (N × axes, m): the reference after the machine's setpoint limiter.

    Where the limiter never acted (``run.limiter`` all False) this is the reference itself. Otherwise the
    machine is rebuilt from the preset recorded in ``run.meta["preset"]`` and its ``limit`` applied (the
    limiter is deterministic); a run without a recorded preset keeps its reference, with a warning.
    The measured position responds to these setpoints, not to the unlimited reference: models trained
    on the unlimited reference must learn the limiter's state too (measured: 59 / 53 µm validation std
    instead of 11 / 8 µm with sharp, limiter-active data). Used by the ANN and LTI identification.
    """
    r = run.reference.r
    if run.limiter is None or not np.any(run.limiter):
        return r
    preset = run.meta.get("preset")
    if not isinstance(preset, dict):
        print(
            "warning: the setpoint limiter acted in a run without a recorded machine preset; "
            "training on its unlimited reference",
            file=sys.stderr,
        )
        return r
    key = preset_hash(preset)
    if key not in _LIMITER_MACHINES:
        _LIMITER_MACHINES[key] = load_machine(preset)
    machine = _LIMITER_MACHINES[key]
    if not hasattr(machine, "limit"):
        return r
    return machine.limit(run.reference)[0]
