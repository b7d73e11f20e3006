"""One configuration idiom (precomp._config): every TOML of the package matches its settings dataclass.

For each file: every key is a field and every field a key, the package's file loads, and a copy with an unknown
or a missing key is refused in one line naming the key.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

import precomp.job
from precomp import _config, excite, geometry, logs
from precomp.errors import PrecompError
from precomp.feedforward.config import FEEDFORWARD_TOML, HYBRID_TOML, FeedforwardConfig, HybridConfig
from precomp.ident import ann, lti, validate
from precomp.optimize import ilc as optimize_ilc
from precomp.optimize import settings as optimize_settings
from precomp.optimize.settings import OptimizerSettings, ProblemSettings, Stage1Settings, Stage2Settings
from precomp.trajectory import DEFAULT_RATE_HZ
from precomp.workflows import generations, sweep


@dataclass(frozen=True)
class OptimizeFile:
    """The tables of ``optimize.toml`` (``OptimizerSettings`` adds a ``source`` field of its own)."""

    problem: ProblemSettings
    stage1: Stage1Settings
    stage2: Stage2Settings


#: (the package's file, its layout, its reader)
CONFIGS: list[tuple[Path, type, Callable[[Path], Any]]] = [
    (excite.CONFIG_PATH, excite.ExciteSettings, excite.ExciteSettings.load),
    (ann.CONFIG_PATH, ann.ANNSettings, ann.ANNSettings.load),
    (lti.CONFIG_PATH, lti.LTISettings, lti.LTISettings.load),
    (validate.CONFIG_PATH, validate.ValidationSettings, validate.ValidationSettings.load),
    (logs.CONFIG_PATH, logs.LogSettings, logs.LogSettings.load),
    (geometry.CONFIG_PATH, geometry.GeometrySettings, geometry.GeometrySettings.load),
    (sweep.CONFIG_PATH, sweep.SweepSettings, sweep.SweepSettings.load),
    (generations.CONFIG_PATH, generations.GenerationSettings, generations.GenerationSettings.load),
    (optimize_settings.CONFIG_PATH, OptimizeFile, OptimizerSettings.load),
    (FEEDFORWARD_TOML, FeedforwardConfig, FeedforwardConfig.load),
    (HYBRID_TOML, HybridConfig, HybridConfig.load),
    (precomp.job.CONFIG_PATH, precomp.job.JobSettings, precomp.job.JobSettings.load),
    (optimize_ilc.CONFIG_PATH, optimize_ilc.RefineSettings, optimize_ilc.RefineSettings.load),
]


def _first_key(cls: type) -> str | None:
    """The first field of ``cls`` that is a plain key of its table (neither a settings table nor a dict)."""
    hints = typing.get_type_hints(cls)
    plain = [n for n, h in hints.items() if not dataclasses.is_dataclass(h) and typing.get_origin(h) is not dict]
    return next((f.name for f in dataclasses.fields(cls) if f.name in plain), None)


def _tables(cls: type, prefix: str | None = None) -> list[tuple[str | None, type]]:
    """``(table, settings class)`` of ``cls``'s file: the top level if it has keys, then each nested table.

    A field typed as a dict (``sweep.toml [groups]``) holds data, whose keys are not checked.
    """
    hints = typing.get_type_hints(cls)
    nested = [f.name for f in dataclasses.fields(cls) if dataclasses.is_dataclass(hints[f.name])]
    out = [(prefix, cls)] if _first_key(cls) is not None else []
    for name in nested:
        out += _tables(hints[name], name if prefix is None else f"{prefix}.{name}")
    return out


TABLES = [(path, cls, load, table) for path, root, load in CONFIGS for table, cls in _tables(root)]
TABLE_IDS = [path.name if table is None else f"{path.name}[{table}]" for path, _, _, table in TABLES]

_HEADER = re.compile(r"^\[([^\[\]]+)\]\s*(#.*)?$")


def _section(lines: list[str], table: str | None) -> tuple[int, int]:
    """The line range of ``table``'s keys (the top level when None), up to the next table header."""
    headers = [(i, m.group(1).strip()) for i, line in enumerate(lines) if (m := _HEADER.match(line.strip()))]
    if table is None:
        return 0, headers[0][0] if headers else len(lines)
    start = next(i for i, name in headers if name == table) + 1
    return start, next((i for i, _ in headers if i >= start), len(lines))


def _with_unknown_key(text: str, table: str | None, key: str) -> str:
    lines = text.splitlines()
    start, _ = _section(lines, table)
    return "\n".join([*lines[:start], f"{key} = 1", *lines[start:]]) + "\n"


def _without_key(text: str, table: str | None, key: str) -> str:
    lines = text.splitlines()
    start, end = _section(lines, table)
    hit = next(i for i in range(start, end) if re.match(rf"{re.escape(key)}\s*=", lines[i]))
    return "\n".join(lines[:hit] + lines[hit + 1 :]) + "\n"


@pytest.mark.parametrize(("path", "root", "load"), CONFIGS, ids=[p.name for p, _, _ in CONFIGS])
def test_every_key_is_a_field_and_every_field_a_key(path: Path, root: type, load: Callable[[Path], Any]) -> None:
    assert _config.keys_match(root, _config.read_toml(path)) == []


@pytest.mark.parametrize(("path", "root", "load"), CONFIGS, ids=[p.name for p, _, _ in CONFIGS])
def test_the_package_file_loads(path: Path, root: type, load: Callable[[Path], Any]) -> None:
    settings = load(path)
    assert dataclasses.is_dataclass(settings)


@pytest.mark.parametrize(("path", "cls", "load", "table"), TABLES, ids=TABLE_IDS)
def test_an_unknown_key_is_refused(
    path: Path, cls: type, load: Callable[[Path], Any], table: str | None, tmp_path: Path
) -> None:
    bad = tmp_path / path.name
    bad.write_text(_with_unknown_key(path.read_text(encoding="utf-8"), table, "no_such_key"), encoding="utf-8")
    with pytest.raises(PrecompError, match="no_such_key"):
        load(bad)


@pytest.mark.parametrize(("path", "cls", "load", "table"), TABLES, ids=TABLE_IDS)
def test_a_missing_key_is_refused(
    path: Path, cls: type, load: Callable[[Path], Any], table: str | None, tmp_path: Path
) -> None:
    key = _first_key(cls)
    assert key is not None
    bad = tmp_path / path.name
    bad.write_text(_without_key(path.read_text(encoding="utf-8"), table, key), encoding="utf-8")
    with pytest.raises(PrecompError, match=rf"missing key\(s\).*\b{re.escape(key)}\b"):
        load(bad)


def test_changed_settings_are_checked_like_the_file() -> None:
    cfg = excite.load_config()
    assert cfg.with_plan(run_duration_s=(2.0, 4.0)).plan.run_duration_s == (2.0, 4.0)
    with pytest.raises(PrecompError, match="no_such_key"):
        cfg.with_shapes(no_such_key=1.0)
    with pytest.raises(PrecompError, match="sharp_fraction"):
        cfg.with_shapes(sharp_fraction=2.0)


def test_the_reference_rate_has_one_definition() -> None:
    """excite.toml and ann.toml take the rate from precomp.trajectory.DEFAULT_RATE_HZ; models record it."""
    assert "rate_hz" not in _config.read_toml(excite.CONFIG_PATH)
    assert "rate_hz" not in _config.read_toml(ann.CONFIG_PATH)["model"]
    assert ann.AxisModel(progress=False).config()["rate_hz"] == DEFAULT_RATE_HZ
