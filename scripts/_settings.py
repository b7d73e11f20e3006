"""Optimizer settings changed for one study (``--stage1`` / ``--stage2 KEY=VALUE``), parsed and checked once,
before any work; the package's own settings are not touched."""

from __future__ import annotations

import argparse
from typing import Any


def _value(text: str) -> Any:
    """A TOML-like value: an int, a float, true / false, else the text itself."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def setting_changes(parser: argparse.ArgumentParser, table: str, pairs: list[str]) -> dict[str, Any]:
    """``["start_lead_s=0.1", ...]`` → {"start_lead_s": 0.1, ...} for optimize.toml's ``[table]`` ("stage1" or
    "stage2"), checked against the settings (an unknown key or a bad value is ``parser``'s one-line error)."""
    from precomp.errors import PrecompError
    from precomp.optimize.settings import default_settings

    changes: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            parser.error(f"--{table} takes KEY=VALUE, got {pair!r}")
        changes[key] = _value(text)
    if changes:
        try:
            getattr(default_settings(), f"with_{table}")(**changes)
        except PrecompError as exc:
            parser.error(str(exc))
        except (TypeError, ValueError) as exc:  # a text where the setting is a number
            parser.error(f"--{table} {' '.join(pairs)}: {exc}")
    return changes
