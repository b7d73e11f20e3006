"""Where a script's results came from (the checkout's commit, for the ``"commit"`` field of docs/results files), and
writing such a file."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def commit() -> str | None:
    """The checkout's short commit hash, with "-dirty" if tracked files changed; None outside a git checkout."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short=7", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True
        )
    except OSError:
        return None
    if head.returncode != 0:
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def results(title: str, description: str, command: str, records: list[dict[str, Any]]) -> dict[str, Any]:
    """A docs/results file's object for ``records`` made by ``command`` on this checkout's commit."""
    return {"title": title, "description": description, "command": command, "commit": commit(), "records": records}


def write_results(folder: Path, name: str, result: dict[str, Any]) -> Path:
    """Write ``result`` as ``folder/name`` (docs/results/ format, rendered by render_results.py) through a temporary
    file, so that a crash never leaves half a file there (the folder is made if missing); returns the path."""
    path = Path(folder) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(result, indent=1, ensure_ascii=False) + "\n")
    tmp.replace(path)
    return path
