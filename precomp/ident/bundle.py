"""A model folder as one typed object: the LTI model and the per-axis sequence models of one machine.

:meth:`ModelBundle.load` reads ``lti.json``, ``ann_<axis>.pt`` and ``metadata.json``, refuses models made for
another machine than the one given, and checks that the axis models share one reference rate. The optimizer
(stage 1 uses ``lti``, stage 2 ``sequence_models``) and ``validate-models`` take the bundle and trust it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from precomp.errors import PrecompError
from precomp.ident.ann import AxisModel, state_checksum
from precomp.ident.ensemble import EnsembleAxisModel
from precomp.ident.io import (
    check_machine,
    default_models_dir,
    machine_info,
    machine_of_models,
    read_metadata,
    write_metadata,
)
from precomp.ident.lti import LTIModel
from precomp.machine import Machine, load_machine

MODEL_FILES = "lti.json, ann_<axis>.pt, metadata.json"


@dataclass(frozen=True, eq=False)
class ModelBundle:
    """The models of one machine. ``axes`` in order; ``ann[axis]`` the axis's sequence model (an
    :class:`~precomp.ident.ann.AxisModel`, a causal model of the next position from past references, or the mean of
    several, an :class:`~precomp.ident.ensemble.EnsembleAxisModel`, where ``metadata.json`` lists members);
    ``rate_hz`` the reference rate they were made at (Hz); ``machine`` and ``machine_hash`` the machine
    (preset name and hash) they were made for; ``folder`` where they were read from."""

    lti: LTIModel | None
    ann: dict[str, AxisModel | EnsembleAxisModel]
    axes: tuple[str, ...]
    rate_hz: float
    machine: str
    machine_hash: str
    folder: Path

    @classmethod
    def load(cls, models_dir: str | Path | None, machine: Any, require_lti: bool = True) -> ModelBundle:
        """The models of ``models_dir`` (default: the shipped models), refused unless made for ``machine``.

        ``require_lti``: refuse a folder without ``lti.json`` (the optimizer's stage 1 needs it); without it
        ``lti`` is None (``validate-models`` on freshly trained ANNs).
        """
        folder = Path(models_dir) if models_dir is not None else default_models_dir()
        if not (folder / "metadata.json").is_file():
            raise PrecompError(f"{folder}: no models here (expected {MODEL_FILES})")
        has_lti = (folder / "lti.json").is_file()
        if require_lti and not has_lti:
            raise PrecompError(f"{folder}: no lti.json (stage 1 needs the LTI model)")
        axes = tuple(machine.axes)
        ann = {a: _axis_model(folder, a, machine) for a in axes}
        lti = LTIModel.load(folder / "lti.json") if has_lti else None
        if lti is not None:
            try:
                check_machine(lti.meta, machine)
            except PrecompError as exc:
                raise PrecompError(f"{folder / 'lti.json'}: {exc}") from None
            if tuple(lti.axes) != axes:
                raise PrecompError(
                    f"{folder / 'lti.json'}: a model of axes {', '.join(lti.axes)}, the machine has {', '.join(axes)}"
                )
        rates = {a: float(m.rate_hz) for a, m in ann.items()}
        if len(set(rates.values())) != 1:
            listed = ", ".join(f"{a} {r:g} Hz" for a, r in rates.items())
            raise PrecompError(f"{folder}: the axis models were made at different reference rates ({listed})")
        declared = getattr(machine, "preset", {}).get("machine", {}).get("rate_hz")
        if declared is not None and abs(float(declared) - rates[axes[0]]) > 1e-9 * float(declared):
            raise PrecompError(
                f"{folder}: models made at {rates[axes[0]]:g} Hz, but {machine.name} takes references at "
                f"{float(declared):g} Hz ([machine] rate_hz)"
            )
        info = machine_info(machine)
        return cls(lti, ann, axes, rates[axes[0]], info["machine"], info["preset_hash"], folder)

    @classmethod
    def load_with_machine(
        cls, models_dir: str | Path | None, machine: str | Path | Machine | None = None, require_lti: bool = True
    ) -> tuple[Machine, ModelBundle]:
        """The machine and the models of ``models_dir``: ``machine`` (a name, a machine file or a Machine) where
        given, else the machine the models were made for (recorded in their metadata); models made for another
        machine than the one named are refused in one line naming both."""
        folder = Path(models_dir) if models_dir is not None else default_models_dir()
        if machine is None:
            meta_path = folder / "metadata.json"
            if not meta_path.is_file():
                raise PrecompError(f"{folder}: no models here (expected {MODEL_FILES})")
            chosen = load_machine(machine_of_models(read_metadata(meta_path), str(meta_path)))
        else:
            chosen = machine if isinstance(machine, Machine) else load_machine(machine)
        return chosen, cls.load(folder, chosen, require_lti)

    @property
    def sequence_models(self) -> tuple[AxisModel | EnsembleAxisModel, ...]:
        """The axis models in axis order (stage 2's ``models``)."""
        return tuple(self.ann[a] for a in self.axes)

    def predict(self, reference: np.ndarray) -> dict[str, np.ndarray]:
        """Predicted positions (N × axes, m) of the ANNs (and the LTI model, if any) for a reference (N × axes, m)."""
        out = {"ann": np.stack([self.ann[a].predict(reference[:, j]) for j, a in enumerate(self.axes)], axis=1)}
        if self.lti is not None:
            out["lti"] = self.lti.simulate(reference, rate_hz=self.rate_hz)
        return out


def _axis_model(folder: Path, axis: str, machine: Any) -> AxisModel | EnsembleAxisModel:
    """``ann_<axis>.pt``, or the ensemble of it and the members ``metadata.json`` lists, each checked against its
    recorded checksum and ``machine``."""
    first = AxisModel.load(
        folder / f"ann_{axis}.pt", machine=machine, axis=axis, checksum=recorded_checksums(folder, (axis,))[axis]
    )
    members = read_metadata(folder / "metadata.json")["axes"][axis].get("members", [])
    if not members:
        return first
    if not isinstance(members, list) or not all(
        isinstance(m, dict) and isinstance(m.get("file"), str) and isinstance(m.get("checksum"), str) for m in members
    ):
        raise PrecompError(f"{folder / 'metadata.json'}: axis {axis}'s members must each name a file and a checksum")
    rest = []
    for m in members:
        path = folder / m["file"]
        if path.parent != folder or not path.name.startswith(f"ann_{axis}_"):
            raise PrecompError(f"{folder / 'metadata.json'}: member {m['file']!r} is not an ann_{axis}_<k>.pt here")
        rest.append(AxisModel.load(path, machine=machine, axis=axis, checksum=m["checksum"]))
    return EnsembleAxisModel([first, *rest])


def recorded_checksums(folder: Path, axes: tuple[str, ...]) -> dict[str, str]:
    """The checksum ``metadata.json`` records for each axis's ``ann_<axis>.pt``; refused where one is missing."""
    path = folder / "metadata.json"
    entries = read_metadata(path).get("axes")
    out = {}
    for a in axes:
        entry = entries.get(a) if isinstance(entries, dict) else None
        checksum = entry.get("checksum") if isinstance(entry, dict) else None
        if not isinstance(checksum, str):
            raise PrecompError(
                f"{path}: records no checksum for ann_{a}.pt (models saved before checksums existed: add them"
                f" with `python scripts/add_model_checksums.py {folder}` if the files are known good)"
            )
        out[a] = checksum
    return out


def add_checksums(models_dir: str | Path) -> dict[str, str]:
    """Record in ``metadata.json`` the checksum and axis of every ``ann_<axis>.pt`` it lists, and give ``lti.json``
    its own checksum; the weights are not rewritten. For folders saved before checksums existed (the shipped
    ``models/`` was converted so). Returns the checksums by axis."""
    import torch

    folder = Path(models_dir)
    meta = read_metadata(folder / "metadata.json")
    entries = meta.get("axes")
    if not isinstance(entries, dict) or not entries:
        raise PrecompError(f"{folder / 'metadata.json'}: lists no axis models")
    out = {}
    for axis, entry in entries.items():
        path = folder / str(entry.get("file", f"ann_{axis}.pt"))
        state = torch.load(path, map_location="cpu", weights_only=True)
        AxisModel.from_state(state, source=str(path), axis=axis)  # usable, and the model of this axis
        entry["checksum"] = out[axis] = state_checksum(state)
    write_metadata(folder / "metadata.json", meta)
    if (folder / "lti.json").is_file():
        LTIModel.load(folder / "lti.json").save(folder / "lti.json")
    return out
