"""Model files and their metadata: which machine a model was made for, from which data.

Every model carries a flat metadata dict with at least::

    {"machine": machine name, "preset_hash": preset_hash(machine file), "dataset_hash": ..., "precomp_version": ...}

(the same ``machine`` / ``preset_hash`` keys as a run's meta) and, where the runs carried it, the machine file
itself (``machine_file``), so that :func:`machine_of_models` can rebuild the machine a model folder was made for.
:func:`check_machine` refuses a model whose hash differs from the machine it is used with.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import precomp
from precomp import __version__
from precomp._files import atomic_write
from precomp.errors import PrecompError
from precomp.machine.presets import bundled_presets, check_preset, load_preset, preset_hash

if TYPE_CHECKING:
    from precomp.logs import Run


def write_metadata(path: str | Path, meta: dict[str, Any]) -> Path:
    """Write ``meta`` as indented JSON (temporary name, then renamed). Returns the path."""
    path = Path(path)
    try:
        text = json.dumps(meta, indent=1, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise PrecompError(f"{path}: metadata is not JSON-serialisable ({exc})") from None
    with atomic_write(path, "w") as fh:
        fh.write(text + "\n")
    return path


def read_metadata(path: str | Path) -> dict[str, Any]:
    """Read a JSON metadata file written by :func:`write_metadata` (a JSON object)."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PrecompError(f"{path}: no such metadata file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PrecompError(f"{path}: not a readable JSON metadata file ({exc})") from None
    if not isinstance(obj, dict):
        raise PrecompError(f"{path}: metadata must be a JSON object")
    return obj


def machine_info(machine_or_preset: Any) -> dict[str, Any]:
    """``{"machine": name, "preset_hash": hash, "machine_file": dict}`` of a Machine, a parsed machine file, or a
    machine name/path."""
    if hasattr(machine_or_preset, "preset_hash") and hasattr(machine_or_preset, "name"):
        return {
            "machine": str(machine_or_preset.name),
            "preset_hash": str(machine_or_preset.preset_hash),
            "machine_file": getattr(machine_or_preset, "preset", None),
        }
    preset = machine_or_preset if isinstance(machine_or_preset, dict) else load_preset(machine_or_preset)
    try:
        name = str(preset["machine"]["name"])
    except (KeyError, TypeError):
        raise PrecompError("machine file has no [machine] name") from None
    return {"machine": name, "preset_hash": preset_hash(preset), "machine_file": preset}


def check_machine(meta: dict[str, Any], machine_or_preset: Any) -> None:
    """Refuse a model (its metadata ``meta``) made for another machine preset than ``machine_or_preset``.

    A model without a recorded preset hash (e.g. identified from imported logs) is refused too,
    since nothing says it describes this machine.
    """
    this = machine_info(machine_or_preset)
    name, digest = meta.get("machine"), meta.get("preset_hash")
    if digest is None:
        raise PrecompError(
            f"model made for an unknown machine (no preset hash recorded), this machine is "
            f"{this['machine']} (hash {this['preset_hash']}); identify it with --machine"
        )
    if digest != this["preset_hash"]:
        raise PrecompError(
            f"models made for machine {name} (hash {digest}), not for {this['machine']} "
            f"(hash {this['preset_hash']}); use that machine's models, or train models for this one"
        )


def check_models_machine(models_dir: str | Path | None, machine_or_preset: Any) -> None:
    """Refuse, in one line, a model folder (default: the shipped models) made for another machine than
    ``machine_or_preset``, from its ``metadata.json`` alone: no weights are read (a check before long work)."""
    folder = Path(models_dir) if models_dir is not None else default_models_dir()
    meta = read_metadata(folder / "metadata.json")
    try:
        check_machine(meta, machine_or_preset)
    except PrecompError as exc:
        raise PrecompError(f"{folder}: {exc}", option="machine") from None


def machine_of_runs(runs: Sequence[Run]) -> dict[str, Any]:
    """``{"machine": name, "preset_hash": hash, "machine_file": dict or None}`` shared by all runs (None for runs
    without them); ``machine_file`` is the machine file the runs carry (``meta["preset"]``) when its hash agrees.

    Runs from different machines (or presets) are refused: one model describes one machine.
    """
    found = {(r.meta.get("machine"), r.meta.get("preset_hash")) for r in runs}
    if len(found) > 1:
        listed = ", ".join(f"{n} ({h})" for n, h in sorted(found, key=str))
        raise PrecompError(f"the runs come from different machines or presets: {listed}")
    name, digest = found.pop() if found else (None, None)
    files = [r.meta.get("preset") for r in runs]
    described = files[0] if files and isinstance(files[0], dict) and preset_hash(files[0]) == digest else None
    return {"machine": name, "preset_hash": digest, "machine_file": described}


def machine_of_models(meta: dict[str, Any], where: str) -> dict[str, Any]:
    """The machine file a model folder's metadata ``meta`` (read from ``where``) was made for: the one it carries,
    else the bundled machine of that name and hash; refused (naming the machine) where neither is there."""
    name, digest = meta.get("machine"), meta.get("preset_hash")
    described = meta.get("machine_file")
    if isinstance(described, dict) and preset_hash(described) == digest:
        check_preset(described, f"{where}: machine_file")
        return described
    if isinstance(name, str) and name in bundled_presets():
        bundled = load_preset(name)
        if preset_hash(bundled) == digest:
            return bundled
    if not name:
        raise PrecompError(f"{where}: the models record no machine; name it with --machine", option="machine")
    raise PrecompError(
        f"{where}: the models were made for machine {name} (hash {digest}), which is not bundled and not recorded "
        f"with them; name its file with --machine FILE.toml",
        option="machine",
    )


def dataset_hash(paths: Iterable[str | Path]) -> str:
    """sha256 (hex) over the files' names and contents, in name order (independent of their folders)."""
    files = sorted((Path(p) for p in paths), key=lambda p: (p.name, str(p)))
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode() + b"\0")
        try:
            with open(p, "rb") as fh:
                for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                    h.update(block)
        except OSError as exc:
            raise PrecompError(f"{p}: cannot read ({exc})") from None
        h.update(b"\0")
    return h.hexdigest()


def model_metadata(machine: dict[str, Any], data_paths: Iterable[str | Path] = (), **extra: Any) -> dict[str, Any]:
    """The common metadata of a model: machine name + preset hash (and the machine file where known), data-set
    hash, precomp version, ``extra``."""
    paths = list(data_paths)
    described = machine.get("machine_file")
    return {
        "machine": machine.get("machine"),
        "preset_hash": machine.get("preset_hash"),
        **({"machine_file": described} if isinstance(described, dict) else {}),
        "dataset_hash": dataset_hash(paths) if paths else None,
        "n_files": len(paths),
        "precomp_version": __version__,
        **extra,
    }


def expand_data_paths(items: Iterable[str | Path], suffix: str = ".mcap") -> list[Path]:
    """Files named directly, and the ``*suffix`` files inside named directories (sorted); errors on missing ones."""
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(p.rglob(f"*{suffix}"))
            if not found:
                raise PrecompError(f"{p}: no {suffix} files in this directory")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise PrecompError(f"{p}: no such file or directory")
    if not out:
        raise PrecompError("no data files given")
    return out


def default_models_dir() -> Path:
    """The shipped models: ``models/`` of a source checkout, else the copy bundled in the wheel."""
    root = Path(precomp.__file__).resolve().parent
    for candidate in (root.parent / "models", root / "_bundled" / "models"):
        if (candidate / "metadata.json").is_file():
            return candidate
    return root.parent / "models"
