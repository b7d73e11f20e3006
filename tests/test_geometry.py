"""precomp.geometry: SVG units, axes, placement, holes, start points, sampling, curvature, bad input, bundled parts."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from precomp.errors import PrecompError
from precomp.geometry import (
    Contour,
    bundled_geometries,
    bundled_geometry,
    geometry_config,
    glyph_svg,
    load_part,
    part_from_svg,
)
from precomp.machine.presets import load_preset, preset_limits
from precomp.trajectory import Limits

REPO = Path(__file__).resolve().parent.parent
PAPER_PARTS = ("letter_u", "letter_r", "letter_c", "letter_h", "airfoil")
NM = 1e-9
DEFAULT_LIMITS = preset_limits(load_preset())  # the default machine's workspace: 380 x 380 mm


def svg(body: str, attrs: str = 'width="100mm" height="100mm" viewBox="0 0 100 100"') -> bytes:
    return f'<svg xmlns="http://www.w3.org/2000/svg" {attrs}>{body}</svg>'.encode()


def square_path(side: float, x0: float = 0.0, y0: float = 0.0) -> str:
    return f'<path d="M{x0!r},{y0!r} h{side!r} v{side!r} h{-side!r} Z"/>'


def dist_to_segments(q: np.ndarray, contour: Contour) -> np.ndarray:
    """Exact distance of each point of q (n, 2) to the contour's polyline (brute force)."""
    a, b = contour.segments()
    d = b - a
    rel = q[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum("nkj,kj->nk", rel, d) / np.einsum("kj,kj->k", d, d), 0.0, 1.0)
    return np.hypot(*(rel - t[..., None] * d).transpose(2, 0, 1)).min(axis=1)


def has_vertex(contour: Contour, xy_m: tuple[float, float], tol: float = NM) -> bool:
    return bool(np.hypot(*(contour.points - np.asarray(xy_m)).T).min() < tol)


# --------------------------------------------------------------------------- units, axes, placement


SIDE_MM = 10.0
UNIT_CASES = {
    "mm": ('width="10mm" height="10mm" viewBox="0 0 10 10"', 10.0),
    "unitless=mm": ('width="10" height="10" viewBox="0 0 10 10"', 10.0),
    "cm": ('width="1cm" height="1cm" viewBox="0 0 1 1"', 1.0),
    "in": ('width="2in" height="2in" viewBox="0 0 2 2"', SIDE_MM / 25.4),
    "px": ('width="96px" height="96px" viewBox="0 0 96 96"', SIDE_MM / 25.4 * 96),
    "pt": ('width="72pt" height="72pt" viewBox="0 0 72 72"', SIDE_MM / 25.4 * 72),
    "px, no viewBox": ('width="200px" height="200px"', SIDE_MM / 25.4 * 96),
    "mm, no viewBox": ('width="50mm" height="50mm"', 10.0),
    "no size at all": ("", 10.0),
    "viewBox scaled 1:10": ('width="100mm" height="100mm" viewBox="0 0 1000 1000"', 100.0),
    "viewBox only": ('viewBox="-5 -5 20 20"', 10.0),
}


@pytest.mark.parametrize("case", list(UNIT_CASES))
def test_a_10mm_square_in_any_unit_gives_the_same_contour(case: str) -> None:
    attrs, side = UNIT_CASES[case]
    reference = part_from_svg(svg(square_path(10.0), UNIT_CASES["mm"][0])).contours[0]
    got = part_from_svg(svg(square_path(side), attrs)).contours[0]
    assert got.points.shape == reference.points.shape
    assert np.abs(got.points - reference.points).max() < 1 * NM
    assert got.length == pytest.approx(4 * SIDE_MM * 1e-3, abs=4 * NM)


def test_meet_scaling_uses_the_smaller_scale_and_none_stretches() -> None:
    body = square_path(10.0)
    meet = part_from_svg(svg(body, 'width="20mm" height="40mm" viewBox="0 0 10 10"')).bounds
    stretched = part_from_svg(svg(body, 'width="20mm" height="40mm" viewBox="0 0 10 10" preserveAspectRatio="none"'))
    assert np.ptp(meet, axis=1) == pytest.approx([0.020, 0.020], abs=NM)
    assert np.ptp(stretched.bounds, axis=1) == pytest.approx([0.020, 0.040], abs=NM)


def test_y_axis_is_flipped_and_part_centred() -> None:
    # SVG y points down: (0,0) is the top-left corner, (0,5) lies below it.
    part = part_from_svg(svg('<path d="M0,0 L10,0 L0,5 Z"/>'))
    (c,) = part.contours
    assert part.bounds == pytest.approx(np.array([[-0.005, 0.005], [-0.0025, 0.0025]]), abs=NM)
    assert c.points[0] == pytest.approx([-0.005, 0.0025], abs=NM)  # top-left stays top-left
    assert has_vertex(c, (0.005, 0.0025)) and has_vertex(c, (-0.005, -0.0025))
    assert c.signed_area > 0  # CW in y-up as drawn, so it was reversed to CCW


def test_transforms_are_applied() -> None:
    body = f'<g transform="translate(30 40) rotate(90)">{square_path(10.0)}</g><path d="M0,0 h1 v2 h-1 Z"/>'
    part = part_from_svg(svg(body))
    assert np.ptp(part.bounds, axis=1) == pytest.approx([0.030, 0.050], abs=NM)  # rotate(-90) would give 40 x 40


def test_origin_places_the_bounding_box_centre() -> None:
    body = square_path(10.0, 3.0, 7.0)
    assert part_from_svg(svg(body)).bounds.mean(axis=1) == pytest.approx([0.0, 0.0], abs=NM)
    moved = part_from_svg(svg(body), origin_m=(0.05, -0.02))
    assert moved.bounds.mean(axis=1) == pytest.approx([0.05, -0.02], abs=NM)
    assert np.ptp(moved.bounds, axis=1) == pytest.approx([0.010, 0.010], abs=NM)


def test_part_outside_the_workspace_names_by_how_much() -> None:
    limits = Limits.from_values([-0.1, 0.1], 1.0, 10.0)
    with pytest.raises(PrecompError, match=r"leaves the workspace by 5\.000 mm on the \+x side"):
        part_from_svg(svg(square_path(10.0)), origin_m=(0.1, 0.0), limits=limits)
    with pytest.raises(PrecompError, match=r"leaves the workspace by 1\.000 mm on the -y side"):
        part_from_svg(svg(square_path(10.0)), origin_m=(0.0, -0.096), limits=limits)
    part_from_svg(svg(square_path(10.0)), origin_m=(0.095, 0.0), limits=limits)  # exactly fits


def test_part_larger_than_the_default_workspace() -> None:
    with pytest.raises(PrecompError, match=r"larger than the workspace \(380\.000 x 380\.000 mm\) by 20\.000 mm in x"):
        part_from_svg(
            svg(square_path(400.0), 'width="500mm" height="500mm" viewBox="0 0 500 500"'), limits=DEFAULT_LIMITS
        )
    # without a machine's limits the part is only placed
    assert part_from_svg(svg(square_path(400.0), 'width="500mm" height="500mm" viewBox="0 0 500 500"')).contours


# --------------------------------------------------------------------------- holes, orientation, start points


def test_glyph_with_a_hole_loads_as_two_contours_of_opposite_orientation() -> None:
    part = part_from_svg(glyph_svg("o").encode(), "letter_o.svg")
    assert len(part.contours) == 2
    outer, hole = part.contours  # outer contours come first (the font draws the hole first)
    assert not outer.is_hole and hole.is_hole
    assert (outer.name, hole.name) == ("letter_o.svg#0", "letter_o.svg#1")
    assert outer.signed_area > 0 > hole.signed_area
    assert abs(hole.signed_area) < outer.signed_area
    assert part.outer is outer
    assert np.ptp(part.bounds[1]) == pytest.approx(0.040, abs=1e-6)


@pytest.mark.parametrize("hole_reversed", [False, True])
def test_holes_by_nesting_whatever_the_drawn_direction(hole_reversed: bool) -> None:
    inner = "M30,30 v40 h40 v-40 Z" if hole_reversed else "M30,30 h40 v40 h-40 Z"
    island = "M45,45 h10 v10 h-10 Z"
    part = part_from_svg(svg(f'<path d="M0,0 h100 v100 h-100 Z {inner}"/><path d="{island}"/>'))
    assert [c.is_hole for c in part.contours] == [False, False, True]  # outer, island, hole
    assert [c.signed_area > 0 for c in part.contours] == [True, True, False]
    # reversing kept each contour's own first point: (30,30) in SVG = (-0.02, +0.02) m after centring and flip
    assert part.contours[2].points[0] == pytest.approx([-0.02, 0.02], abs=NM)
    assert part.contours[1].points[0] == pytest.approx([-0.005, 0.005], abs=NM)


def test_each_contour_starts_at_its_paths_own_first_point() -> None:
    # start in the middle of an edge, drawn clockwise on screen (= counter-clockwise in y-up? no: reversed)
    part = part_from_svg(svg('<path d="M10,5 L10,10 L0,10 L0,0 L10,0 Z"/><rect x="20" y="0" width="10" height="10"/>'))
    first, rect = part.contours
    # bounding box x 0..30, y 0..10 → centre (15, 5); SVG (10,5) → (-5, 0) mm; rect origin (20,0) → (5, 5) mm
    assert first.points[0] == pytest.approx([-0.005, 0.0], abs=NM)
    assert rect.points[0] == pytest.approx([0.005, 0.005], abs=NM)
    assert first.signed_area > 0 and rect.signed_area > 0


def test_glyph_contour_starts_at_the_path_data_moveto() -> None:
    text = glyph_svg("r")
    x, y = (float(v) for v in re.search(r'd="M([-\d.]+),([-\d.]+)', text).groups())
    w, h = (float(v) for v in re.search(r'viewBox="0 0 ([\d.]+) ([\d.]+)"', text).groups())
    part = part_from_svg(text.encode())
    (c,) = part.contours
    # the glyph's ink box sits 1 mm inside the page on every side (glyph_svg's margin)
    expected = np.array([x - w / 2, h / 2 - y]) * 1e-3
    assert c.points[0] == pytest.approx(expected, abs=NM)


# --------------------------------------------------------------------------- resolution, sampling, curvature


@pytest.mark.parametrize(
    "body",
    ['<circle cx="50" cy="50" r="10"/>', '<path d="M60,50 A10,10 0 0 0 40,50 A10,10 0 0 0 60,50 Z"/>'],
    ids=["circle", "arc-path"],
)
def test_circle_polyline_is_accurate_and_uniform(body: str) -> None:
    r = 0.010
    (c,) = part_from_svg(svg(body)).contours
    seg = np.hypot(*np.subtract(*c.segments()[::-1]).T)
    assert seg.std() / seg.mean() < 1e-6  # uniform in arc length
    assert c.length == pytest.approx(2 * math.pi * r, rel=1e-6)
    assert len(c.points) < 10_000
    # chord error: every vertex on the circle, the segments within the configured tolerance inside it
    assert np.hypot(*c.points.T) == pytest.approx(r, abs=NM)
    mids = 0.5 * np.add(*c.segments())
    assert r - np.hypot(*mids.T).min() <= geometry_config().resolution.chord_error_nm * NM * 1.01
    # the metrics test case: a circle traced 20 µm outside is 20 µm ± 0.01 µm away from the polyline
    phi = np.linspace(0, 2 * math.pi, 257)[:-1] + 0.0123
    outside = (r + 20e-6) * np.column_stack([np.cos(phi), np.sin(phi)])
    assert dist_to_segments(outside, c) == pytest.approx(20e-6, abs=0.01e-6)


def test_tangent_angle_and_curvature_on_a_circle() -> None:
    r = 0.010
    (c,) = part_from_svg(svg('<circle cx="50" cy="50" r="10"/>')).contours
    smp = c.sample(0.5e-3)
    phi = np.arctan2(smp.xy[:, 1], smp.xy[:, 0])
    # counter-clockwise: the tangent is the radius direction + 90°
    wrapped = np.angle(np.exp(1j * (smp.alpha - phi - math.pi / 2)))
    assert np.abs(wrapped).max() < 1e-6
    assert np.all(np.diff(smp.alpha) > 0)  # unwrapped, continuous
    assert smp.curvature == pytest.approx(1 / r, rel=1e-4)
    assert smp.normal == pytest.approx(-smp.xy / r, abs=1e-6)  # port side points to the centre


def test_curvature_sign_and_corners_on_a_square_with_a_hole() -> None:
    part = part_from_svg(svg('<path d="M0,0 h40 v40 h-40 Z M10,10 h20 v20 h-20 Z"/>'))
    outer, hole = part.contours
    for contour, sign in ((outer, 1), (hole, -1)):
        smp = contour.sample(1e-3)
        assert np.sum(smp.curvature) * smp.spacing_m == pytest.approx(sign * 2 * math.pi, abs=1e-9)
        corner = np.abs(smp.curvature) > 1.0
        assert corner.sum() >= 4  # the four corners, each θ/h with θ = π/2
        assert np.abs(smp.curvature[~corner]).max() < 1e-6  # straight edges
        big = np.sort(np.abs(smp.curvature))[-4:]
        assert np.all(big > 0.5 * (math.pi / 2) / smp.spacing_m)
        assert np.all(np.sign(smp.curvature[corner]) == sign)


def test_glyph_polyline_within_the_chord_error_of_the_true_curves(monkeypatch: pytest.MonkeyPatch) -> None:
    from scipy.spatial import cKDTree

    path = bundled_geometry("letter_c")
    (coarse,) = load_part(path).contours
    cfg = geometry_config()
    res = cfg.resolution
    chord_error_m = res.chord_error_nm * NM
    finer = replace(res, chord_error_nm=res.chord_error_nm / 100, max_segment_mm=res.max_segment_mm / 4)
    monkeypatch.setattr("precomp.geometry.geometry_config", lambda: replace(cfg, resolution=finer))
    (fine,) = load_part(path).contours
    assert len(fine.points) > 5 * len(coarse.points)
    # distance of every fine point (on the true curve to 0.02 nm) to the nearest of the coarse segments
    a, b = coarse.segments()
    _, idx = cKDTree(0.5 * (a + b)).query(fine.points, k=16)
    rel = fine.points[:, None, :] - a[idx]
    d = b[idx] - a[idx]
    t = np.clip(np.einsum("nkj,nkj->nk", rel, d) / np.einsum("nkj,nkj->nk", d, d), 0.0, 1.0)
    dist = np.hypot(*(rel - t[..., None] * d).transpose(2, 0, 1)).min(axis=1)
    # chord error, plus up to as much again from centring on the two polylines' (inscribed) bounding boxes
    assert dist.max() < 2 * chord_error_m
    assert fine.length == pytest.approx(coarse.length, rel=1e-6)


@pytest.mark.parametrize("spacing_mm", [0.05, 0.3, 1.0, 2.5])
def test_arc_length_sampling_spacing_within_1_percent(spacing_mm: float) -> None:
    part = load_part(REPO / "geometries" / "letter_r.svg")
    (c,) = part.contours
    req = spacing_mm * 1e-3
    smp = c.sample(req)
    assert smp.n == max(3, round(c.length / req))
    assert abs(smp.spacing_m - req) / req < 0.01
    assert np.diff(smp.s) == pytest.approx(smp.spacing_m, rel=1e-9)
    assert smp.s[0] == 0.0 and smp.xy[0] == pytest.approx(c.points[0], abs=1e-15)
    # chords never exceed the arc length between samples; on a letter most are equal to it
    chords = np.hypot(*np.diff(np.vstack([smp.xy, smp.xy[:1]]), axis=0).T)
    assert chords.max() <= smp.spacing_m * (1 + 1e-9)
    assert np.median(chords) == pytest.approx(smp.spacing_m, rel=1e-3)


def test_at_is_vectorised_and_periodic() -> None:
    (c,) = part_from_svg(svg(square_path(10.0))).contours
    L = c.length
    assert c.at(L) == pytest.approx(c.points[0], abs=1e-15)
    assert c.at(np.array([0.0, L])) == pytest.approx(np.vstack([c.points[0]] * 2), abs=1e-15)
    quarter = c.at(np.arange(4) * L / 4)
    assert quarter == pytest.approx(np.array([[-5, 5], [-5, -5], [5, -5], [5, 5]]) * 1e-3, abs=NM)
    s = np.linspace(0, L, 1001)
    assert c.at(s + L) == pytest.approx(c.at(s), abs=1e-12)
    starts, ends = c.segments()
    assert ends[-1] == pytest.approx(c.points[0]) and starts[-1] == pytest.approx(c.points[-1])


# --------------------------------------------------------------------------- bad input


BAD_INPUTS = {
    "not xml": (b"\x89PNG\r\n\x1a\n\x00\x00 binary", r"not an SVG file \(XML parse error"),
    "html": (b"<html><body>hello</body></html>", r"not an SVG file \(root element is <html>"),
    "no contour": (svg(""), r"no closed contour"),
    "only text": (svg("<text x='1' y='1'>r</text>"), r"no closed contour.*<text>"),
    "open path with id": (
        svg('<path id="stroke7" d="M0,0 L30,0 L30,40"/>'),
        r"path 'stroke7' is an open path.*ends 50\.000 mm from its start",
    ),
    "open subpath by index": (
        svg(f'{square_path(5.0)}<path d="M20,20 h10 v10 h-10 Z M50,50 h10"/>'),
        r"path #1 is an open path: its subpath starting at \(50, 50\) ends 10\.000 mm",
    ),
    "open polyline": (svg('<polyline points="0,0 10,0 10,10"/>'), r"polyline #0 is an open path"),
    "self-crossing": (
        svg('<path id="bowtie" d="M0,0 L10,10 L10,0 L0,10 Z"/>'),
        r"path 'bowtie' crosses itself near \(5, 5\)",
    ),
    "two crossing contours": (
        svg(square_path(10.0) + square_path(10.0, 5.0, 5.0)),
        r"path #0 \(contour #0\) and path #1 \(contour #1\) cross or touch",
    ),
    "bad unit": (svg(square_path(5.0), 'width="10em" height="10em"'), r"unsupported unit 'em'"),
    "bad viewBox": (svg(square_path(5.0), 'width="10mm" viewBox="0 0 -1 10"'), r"invalid viewBox"),
    "bad path data": (svg('<path d="M0,0 L10,zz Z"/>'), r"cannot read the SVG's paths"),
    "ellipse": (svg(square_path(5.0) + '<ellipse cx="50" cy="50" rx="5" ry="3"/>'), r"ellipse #0 is not supported"),
    "rounded rect": (svg('<rect id="r1" width="10" height="10" rx="2"/>'), r"rect 'r1' has rounded corners"),
    "elliptical arc": (
        svg('<path d="M60,50 A10,5 0 0 0 40,50 A10,5 0 0 0 60,50 Z"/>'),
        r"path #0 has an elliptical arc \(rx=10, ry=5\)",
    ),
    "too large": (
        svg(square_path(450.0), 'width="500mm" height="500mm" viewBox="0 0 500 500"'),
        r"larger than the workspace .* by 70\.000 mm in x",
    ),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_raises_one_clear_line(case: str, tmp_path: Path) -> None:
    data, pattern = BAD_INPUTS[case]
    f = tmp_path / "bad.svg"
    f.write_bytes(data)
    with pytest.raises(PrecompError) as info:
        load_part(f, limits=DEFAULT_LIMITS)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("bad.svg: ")
    assert re.search(pattern, message), message


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(PrecompError, match="no such file"):
        load_part(tmp_path / "nope.svg")


# --------------------------------------------------------------------------- bundled parts


@pytest.mark.parametrize("name", PAPER_PARTS)
def test_bundled_paper_parts(name: str) -> None:
    path = bundled_geometry(name)
    assert path == bundled_geometry(f"{name}.svg") and path is not None and path.name == f"{name}.svg"
    part = load_part(path)
    (c,) = part.contours  # one outer contour, no holes
    assert not c.is_hole and c.signed_area > 0
    assert c.name == f"{name}.svg#0"
    assert 1_000 < len(c.points) <= 20_000
    size_mm = np.ptp(part.bounds, axis=1) * 1e3
    if name.startswith("letter_"):
        assert size_mm[1] == pytest.approx(40.0, abs=1e-3)
    else:  # chord 150 mm with the leading edge cut away by the spar notch
        assert 145.0 < size_mm[0] < 150.0
        assert 15.0 < size_mm[1] < 25.0


def corner_turns(smp) -> tuple[np.ndarray, np.ndarray]:
    """Total turning (rad) and mean position of each run of consecutive samples turning ≥ 0.2 rad each."""
    turn = smp.curvature * smp.spacing_m
    sharp = np.abs(turn) > 0.2
    runs = np.split(np.arange(smp.n), np.flatnonzero(np.diff(sharp.astype(int))) + 1)
    runs = [r for r in runs if sharp[r[0]]]
    return np.array([turn[r].sum() for r in runs]), np.array([smp.xy[r].mean(axis=0) for r in runs])


def test_airfoil_has_the_spar_notch_at_the_leading_edge() -> None:
    (c,) = load_part(bundled_geometry("airfoil")).contours
    smp = c.sample(0.2e-3)
    turns, where = corner_turns(smp)
    xmin, xmax = smp.xy[:, 0].min(), smp.xy[:, 0].max()
    lead = where[:, 0] < xmin + 10e-3
    # the notch: a rectangle cut into the nose → two right-angle right turns at its bottom, and two sharp
    # left turns where its edges meet the airfoil's surfaces
    assert np.sort(turns[lead])[:2] == pytest.approx([-math.pi / 2] * 2, abs=0.01)
    assert np.sum(lead) == 4 and np.all(np.sort(turns[lead])[2:] > math.pi / 2)
    # the sharp trailing edge (where the contour starts)
    trailing = where[:, 0] > xmax - 1e-3
    assert np.sum(trailing) == 1 and turns[trailing][0] > math.pi / 2
    assert len(turns) == 5
    assert np.sum(smp.curvature) * smp.spacing_m == pytest.approx(2 * math.pi, abs=1e-9)


def test_unknown_bundled_name() -> None:
    assert bundled_geometry("no_such_part") is None
    assert bundled_geometry("../pyproject.toml") is None
    assert set(PAPER_PARTS) <= set(bundled_geometries())


def test_make_geometries_is_deterministic_and_up_to_date(load_script) -> None:
    module = load_script("make_geometries")
    first, second = module.build(), module.build()
    assert first == second
    held_out = ("letter_y", "letter_n", "letter_s", "letter_z")  # issue 5's parts never shown during development
    jobs = ("letter_a", "word_on")  # parts of several contours (issue 17's whole jobs)
    assert sorted(first) == sorted(f"{n}.svg" for n in (*PAPER_PARTS, *held_out, *jobs))
    for name, text in first.items():
        assert (REPO / "geometries" / name).read_text(encoding="utf-8") == text, f"{name} is out of date"
        if name != "letter_z.svg":  # the z glyph has straight edges only
            assert re.search(r" [QC][-\d.]", text), f"{name} lost its Bézier segments"


def test_letter_loads_fast() -> None:
    load_part(bundled_geometry("letter_c"))  # warm the imports
    t0 = time.perf_counter()
    load_part(bundled_geometry("letter_c"))
    assert time.perf_counter() - t0 < 0.5


def test_import_stays_light() -> None:
    heavy = "('trimesh', 'shapely', 'lxml', 'matplotlib')"
    code = f"import sys, precomp.geometry; print(sorted(m for m in {heavy} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_through_the_cli_is_exit_2_with_one_line(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from precomp.cli import main

    data, pattern = BAD_INPUTS[case]
    f = tmp_path / "bad.svg"
    f.write_bytes(data)
    out = tmp_path / "ref.csv"
    assert main(["baseline", str(f), "--time", "1", "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("precomp: error: ")
    assert re.search(pattern, err), err
    assert not out.exists()


# --------------------------------------------------------------------------- hostile documents (issue 22)


def test_entity_reference_in_text_is_not_resolved_and_the_part_loads() -> None:
    doc = (
        b'<?xml version="1.0"?><!DOCTYPE svg [<!ENTITY secret SYSTEM "file:///etc/passwd"><!ENTITY t "x">]>'
        b'<svg xmlns="http://www.w3.org/2000/svg" width="100mm" height="100mm" viewBox="0 0 100 100">'
        b"<title>&t;&secret;</title>" + square_path(10.0).encode() + b"</svg>"
    )
    part = part_from_svg(doc)
    assert len(part.contours) == 1


def test_two_thousand_nested_groups_load_with_all_their_transforms() -> None:
    depth = 2000
    body = '<g transform="translate(0.01,0)">' * depth + square_path(10.0) + "</g>" * depth
    part = part_from_svg(svg(body), origin_m=None)
    (contour,) = part.contours
    # placement moves the centre to the origin: the size is what the transforms must keep
    np.testing.assert_allclose(np.ptp(contour.points, axis=0), [0.01, 0.01], atol=1e-12)


def test_transforms_of_more_than_ten_ancestors_all_apply() -> None:
    from precomp.geometry import _flat_copy, _parse_svg

    body = '<g transform="scale(2)">' * 12 + square_path(10.0) + "</g>" * 12
    flat = _flat_copy(_parse_svg(svg(body), "p.svg"))
    (path,) = list(flat.iter("{*}path"))
    assert path.get("transform") == "matrix(4096.0,0.0,0.0,4096.0,0.0,0.0)"


def test_document_too_deep_for_the_parser_is_one_line() -> None:
    body = "<g>" * 5000 + square_path(10.0) + "</g>" * 5000
    with pytest.raises(PrecompError, match="not an SVG file") as info:
        part_from_svg(svg(body))
    assert "\n" not in str(info.value)


def test_many_contours_nesting_is_fast_and_right() -> None:
    import time

    k = 30  # 900 squares, each with a square hole, and one frame around them all: 1801 contours
    paths = []
    for i in range(k):
        for j in range(k):
            x, y = 1 + 3.0 * i, 1 + 3.0 * j
            paths.append(f'<path d="M{x},{y} h2 v2 h-2 Z M{x + 0.5},{y + 0.5} h1 v1 h-1 Z"/>')
    paths.append(f'<path d="M0.2,0.2 H{3 * k + 0.5} V{3 * k + 0.5} H0.2 Z"/>')
    size = 3 * k + 1
    t0 = time.perf_counter()
    part = part_from_svg(svg("".join(paths), f'width="{size}mm" height="{size}mm" viewBox="0 0 {size} {size}"'))
    elapsed = time.perf_counter() - t0
    holes = [c for c in part.contours if c.is_hole]
    assert len(part.contours) == 2 * k * k + 1 and len(holes) == k * k  # the squares are holes of the frame
    assert all(c.signed_area < 0 for c in holes)
    assert elapsed < 15.0  # O(n²) took 20 s for 900 squares alone
