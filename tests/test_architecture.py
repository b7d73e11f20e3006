"""The package's shape: layers without cycles, short optimizer functions, defaults defined once."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import grimp
import networkx as nx

from precomp.geometry import Contour
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import CONFIG_PATH, OptimizerSettings, default_tol_m
from precomp.trajectory import DEFAULT_RATE_HZ, Limits, baseline

PACKAGE = Path(__file__).resolve().parents[1] / "precomp"


def test_the_package_has_no_import_cycles():
    """Runtime imports between the package's modules form no cycle (type-checking imports aside)."""
    graph = grimp.build_graph("precomp", exclude_type_checking_imports=True, cache_dir=None)
    g = nx.DiGraph()
    for module in graph.modules:
        for imported in graph.find_modules_directly_imported_by(module):
            if imported != "precomp" and not module.startswith(imported + "."):  # a package's own __init__
                g.add_edge(module, imported)
    cycles = [c for c in nx.strongly_connected_components(g) if len(c) > 1]
    assert cycles == []


def test_no_function_in_the_optimizer_is_longer_than_100_lines():
    long = []
    for path in sorted((PACKAGE / "optimize").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 100:
                    long.append(f"{path.name}:{node.lineno} {node.name} ({n} lines)")
    assert long == []


def test_the_default_tolerance_is_defined_once_in_optimize_toml():
    settings = OptimizerSettings.load(CONFIG_PATH)
    assert default_tol_m() == settings.problem.tol_um * 1e-6 > 0
    square = Contour([[0.0, 0.0], [0.01, 0.0], [0.01, 0.01], [0.0, 0.01]], name="square")
    problem = ContourProblem.create(square, Limits.from_values([-0.1, 0.1], 1.0, 10.0), 1.0)
    assert problem.tol_m == default_tol_m()
    # no other configuration file or module writes a tolerance of its own
    others = [p for p in PACKAGE.rglob("*.toml") if p != CONFIG_PATH and re.search(r"^tol_um\s*=", p.read_text(), re.M)]
    literals = [p for p in PACKAGE.rglob("*.py") if re.search(r"\b20(\.0)?e-6\b", p.read_text())]
    assert others == [] and literals == []


def test_the_reference_rate_is_defined_once_in_trajectory():
    square = Contour([[0.0, 0.0], [0.01, 0.0], [0.01, 0.01], [0.0, 0.01]], name="square")
    assert ContourProblem.create(square, Limits.from_values([-0.1, 0.1], 1.0, 10.0), 1.0).rate_hz == DEFAULT_RATE_HZ
    assert baseline(square, 1.0).rate_hz == DEFAULT_RATE_HZ
    # no configuration key or keyword default restates 400 Hz (a machine-file template is the user's to fill in)
    tomls = [p for p in PACKAGE.rglob("*.toml") if p.parent.name != "templates"]
    keys = [p for p in tomls if re.search(r"^rate_hz\s*=\s*400", p.read_text(), re.M)]
    defaults = [p for p in PACKAGE.rglob("*.py") if re.search(r"rate_hz: float = 400", p.read_text())]
    assert keys == [] and defaults == []
