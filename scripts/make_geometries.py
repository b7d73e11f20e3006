#!/usr/bin/env python3
"""Rebuild the bundled test parts in ``geometries/`` (deterministic: running it again gives identical files).

* ``letter_u.svg``, ``letter_r.svg``, ``letter_c.svg``, ``letter_h.svg``: the paper's "Letters" test case,
  rebuilt as glyph outlines of DejaVu Sans Bold (the font matplotlib ships, freely licensed), 40 mm tall
  (glyph bounding box), with the font's quadratic Bézier segments kept.
* ``letter_y.svg``: a held-out part of the same kind (never used while developing the optimizer or the models;
  issue 5's "a part never shown during development"); ``letter_n.svg``, ``letter_s.svg``, ``letter_z.svg``: three
  more, added when the optimizer's last change (stage 1's tolerance band) had been measured, and only run since.
* ``letter_a.svg`` (a part with a hole) and ``word_on.svg`` (a two-letter word, the o with its hole): parts of
  several contours, for whole jobs (``precomp optimize`` joins their contours by travel moves into one program).
* ``airfoil.svg``: the paper's airfoil test case (an Eppler e344 in the paper), rebuilt as an analytic
  NACA 6412 (6 % camber at 40 % chord, 12 % thick, closed trailing edge), chord 150 mm, with a
  rectangular notch cut into the leading edge for the structural spar (paper, Fig. 2c). The surfaces are
  cubic Béziers (Hermite interpolation of the analytic surface, error < 1 µm), the notch straight lines.

Usage: ``python scripts/make_geometries.py [--out DIR] [--check]`` (``--check``: exit 1 if a file differs).

``--check-parts DIR`` writes, instead, the parts made to measure the first try on parts that are not bundled and
that no setting was chosen on (``docs/results/first_try_check_parts.md``): the letters k, m, w, e like the bundled
ones, a five-pointed star (sharp corners at 36°), a closed cubic blob (smooth, varying curvature) and a bracket
(a rounded rectangle of four arcs, a circular hole and a square hole, in a translated group).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

from precomp._files import atomic_write
from precomp.geometry import _num, glyph_svg, svg_document

LETTERS = ("u", "r", "c", "h", "y", "n", "s", "z")
JOBS = {"letter_a": "a", "word_on": "on"}  # parts of several contours: file stem -> text
LETTER_HEIGHT_MM = 40.0

CHORD_MM = 150.0
NACA_M, NACA_P, NACA_T = 0.06, 0.40, 0.12  # NACA 6412
SPAR_DEPTH_MM = 8.0  # notch depth along the chord, measured from the leading edge
SPAR_HEIGHT_MM = 5.0  # notch height, centred on the camber line at the notch bottom
SEGMENTS_PER_SURFACE = 24


def camber(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NACA 4-digit mean line y_c(x) and its slope, x in chords."""
    m, p = NACA_M, NACA_P
    fore = x < p
    yc = np.where(fore, m / p**2 * (2 * p * x - x**2), m / (1 - p) ** 2 * (1 - 2 * p + 2 * p * x - x**2))
    dyc = np.where(fore, 2 * m / p**2 * (p - x), 2 * m / (1 - p) ** 2 * (p - x))
    return yc, dyc


def surface(beta: np.ndarray, upper: bool) -> np.ndarray:
    """Points (n, 2) in chords of the upper or lower surface at x = 1 - cos(beta), beta in [0, π/2].

    Closed-trailing-edge thickness (last coefficient -0.1036), applied normal to the mean line.
    """
    x = 1.0 - np.cos(beta)
    sqrt_x = math.sqrt(2.0) * np.sin(beta / 2)  # = sqrt(x), smooth in beta
    yt = 5 * NACA_T * (0.2969 * sqrt_x - 0.1260 * x - 0.3516 * x**2 + 0.2843 * x**3 - 0.1036 * x**4)
    yc, dyc = camber(x)
    theta = np.arctan(dyc)
    sign = 1.0 if upper else -1.0
    return np.column_stack([x - sign * yt * np.sin(theta), yc + sign * yt * np.cos(theta)])


def surface_beziers(beta0: float, upper: bool) -> list[np.ndarray]:
    """Cubic Béziers (4 x 2 control points, chords) from beta0 to the trailing edge (beta = π/2).

    Knots uniform in beta plus one at the camber's break x = p; tangents by central differences.
    """
    knots = np.linspace(beta0, math.pi / 2, SEGMENTS_PER_SURFACE + 1)
    beta_p = math.acos(1 - NACA_P)
    knots = np.unique(np.concatenate([knots, [beta_p]]))
    eps = 1e-6
    out = []
    for b0, b1 in zip(knots[:-1], knots[1:], strict=True):
        # one-sided differences at the camber break so each segment uses its own side's slope
        p0, p3 = surface(np.array([b0, b1]), upper)
        d0 = (surface(np.array([b0 + eps]), upper)[0] - p0) / eps
        d1 = (p3 - surface(np.array([b1 - eps]), upper)[0]) / eps
        h = (b1 - b0) / 3
        out.append(np.array([p0, p0 + d0 * h, p3 - d1 * h, p3]))
    return out


def airfoil_svg() -> str:
    """The airfoil part as SVG text (mm): trailing edge → upper surface → spar notch → lower surface."""
    c = CHORD_MM
    xd = SPAR_DEPTH_MM / c
    yc_d = float(camber(np.array([xd]))[0][0])
    y_top, y_bot = yc_d + 0.5 * SPAR_HEIGHT_MM / c, yc_d - 0.5 * SPAR_HEIGHT_MM / c
    beta_d = math.acos(1 - xd)
    b_up = brentq(lambda b: surface(np.array([b]), True)[0, 1] - y_top, 1e-9, beta_d, xtol=1e-15)
    b_lo = brentq(lambda b: surface(np.array([b]), False)[0, 1] - y_bot, 1e-9, beta_d, xtol=1e-15)
    upper = [seg[::-1] for seg in reversed(surface_beziers(b_up, True))]  # trailing edge → notch
    lower = surface_beziers(b_lo, False)  # notch → trailing edge

    all_pts = np.vstack(upper + lower) * c
    margin = 1.0
    x0, y1 = all_pts[:, 0].min() - margin, all_pts[:, 1].max() + margin
    width, height = all_pts[:, 0].max() + margin - x0, y1 - (all_pts[:, 1].min() - margin)

    def xy(p: np.ndarray) -> str:  # chords (y up) → SVG mm (y down)
        return f"{_num(p[0] * c - x0)},{_num(y1 - p[1] * c)}"

    d = [f"M{xy(upper[0][0])}"]
    d += [f"C{xy(s[1])} {xy(s[2])} {xy(s[3])}" for s in upper]
    # the notch: along its top edge to its bottom (x = depth), down, and forward to the lower surface
    d += [f"L{xy(np.array([xd, y_top]))}", f"L{xy(np.array([xd, y_bot]))}", f"L{xy(lower[0][0])}"]
    d += [f"C{xy(s[1])} {xy(s[2])} {xy(s[3])}" for s in lower]
    d.append("Z")
    comment = (
        f"NACA 6412 airfoil (closed trailing edge), chord {_num(CHORD_MM)} mm, spar notch"
        f" {_num(SPAR_DEPTH_MM)} x {_num(SPAR_HEIGHT_MM)} mm at the leading edge; made by scripts/make_geometries.py"
    )
    return svg_document(width, height, [("airfoil", " ".join(d))], comment=comment)


def build() -> dict[str, str]:
    """File name → SVG text of every bundled part."""
    files = {f"letter_{ch}.svg": glyph_svg(ch, LETTER_HEIGHT_MM) for ch in LETTERS}
    files.update({f"{name}.svg": glyph_svg(text, LETTER_HEIGHT_MM) for name, text in JOBS.items()})
    files["airfoil.svg"] = airfoil_svg()
    return files


CHECK_LETTERS = ("k", "m", "w", "e")


def star_svg() -> str:
    """A five-pointed star, 40 mm across its points (outer radius 20 mm, inner 8 mm), as one straight-line path."""
    points = []
    for k in range(10):
        radius = 20.0 if k % 2 == 0 else 8.0
        angle = math.pi / 2 + k * math.pi / 5
        points.append((25.0 + radius * math.cos(angle), 25.0 - radius * math.sin(angle)))
    d = "M" + " L".join(f"{_num(x)},{_num(y)}" for x, y in points) + " Z"
    return svg_document(50.0, 50.0, [("star", d)], "a check part of scripts/make_geometries.py")


BLOB_SVG = """<?xml version="1.0" encoding="UTF-8"?>
<!-- a check part of scripts/make_geometries.py: relative, smooth cubic commands -->
<svg xmlns="http://www.w3.org/2000/svg" width="45mm" height="35mm" viewBox="0 0 45 35">
  <path id="blob" fill="none" stroke="black"
    d="M 5 17 c 0 -10 10 -14 18 -10 s 16 -2 17 8 s -6 16 -16 14 s -19 -2 -19 -12 z"/>
</svg>
"""

BRACKET_SVG = """<?xml version="1.0" encoding="UTF-8"?>
<!-- a check part of scripts/make_geometries.py: arcs, a circle and a relative path in a group -->
<svg xmlns="http://www.w3.org/2000/svg" width="60mm" height="40mm" viewBox="0 0 60 40">
  <g transform="translate(5,5)">
    <path fill="none" stroke="black"
      d="M 5 0 H 45 A 5 5 0 0 1 50 5 V 25 A 5 5 0 0 1 45 30 H 5 A 5 5 0 0 1 0 25 V 5 A 5 5 0 0 1 5 0 Z"/>
    <circle cx="15" cy="15" r="6" fill="none" stroke="black"/>
    <path fill="none" stroke="black" d="m 30 10 l 10 0 l 0 10 l -10 0 z"/>
  </g>
</svg>
"""


def check_parts() -> dict[str, str]:
    """File name → SVG text of the check parts (not bundled)."""
    files = {f"letter_{ch}.svg": glyph_svg(ch, LETTER_HEIGHT_MM) for ch in CHECK_LETTERS}
    files.update({"star.svg": star_svg(), "blob.svg": BLOB_SVG, "bracket.svg": BRACKET_SVG})
    return files


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "geometries")
    ap.add_argument("--check", action="store_true", help="only compare with the files in --out; exit 1 if any differ")
    ap.add_argument("--check-parts", type=Path, metavar="DIR", help="write the (not bundled) check parts into DIR")
    args = ap.parse_args(argv)
    if args.check_parts is not None:
        args.check_parts.mkdir(parents=True, exist_ok=True)
    out, files = (args.check_parts, check_parts()) if args.check_parts is not None else (args.out, build())
    differ = []
    for name, text in files.items():
        target = out / name
        if args.check:
            if not target.is_file() or target.read_text(encoding="utf-8") != text:
                differ.append(name)
            continue
        with atomic_write(target, "w") as fh:
            fh.write(text)
        os.chmod(target, 0o644)  # the temporary file was private
        print(f"wrote {target}")
    if differ:
        print(f"out of date: {', '.join(differ)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
