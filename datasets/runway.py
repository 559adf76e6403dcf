"""Runway, threshold marker ("piano keys"), painted markings and ILS geometry in the runway frame R.

Runway frame R (seed paper, section 2-3; see ``docs/frames.md``): origin on the runway centre line,
on the line through the near edges of the threshold bars (for the symmetric markers the standards
prescribe, the middle of that near edge line); X_R lateral, to the right seen from the approach;
Y_R down; Z_R along the runway in the landing direction. The runway surface is the plane
``Y_R = 0``; altitude above the threshold is ``-Y_R`` and the distance to the bars is ``-Z_R``.
The threshold line itself is at ``Z_R = threshold_z_m = -marker_setback_m``.

Geodetic <-> R goes through :attr:`Runway.frame` (a :class:`datasets.geodesy.LocalFrame` anchored
at the R origin); nothing here calls a geodesy library directly.

The file formats (marker files and runway files) are documented in ``docs/formats/runway.md``;
:func:`load_marker` / :func:`load_runway` read them (built-in names or paths) and
:func:`marker_to_toml` / :func:`runway_to_toml` write them. Geometry references: ``/work/shared/
docs/markings.md`` (FAA AC 150/5340-1, ICAO Annex 14, EASA CS ADR-DSN.L.540). Values that are a
convention of ours rather than a standard are marked "convention" in the comments.
"""
from __future__ import annotations

import enum
import math
import re
from dataclasses import dataclass, replace
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
import pydantic
import tomli_w
from numpy.typing import ArrayLike

from datasets import config
from datasets.errors import ConfigError
from datasets.frames import F64
from datasets.geodesy import LocalFrame

__all__ = [
    "Bar", "Marker", "MarkingStandard", "standard_marker", "stripes_for_width",
    "MarkKind", "PaintedMark", "IlsGeometry", "Runway", "RunwayValueError",
    "load_marker", "marker_to_toml", "load_runway", "runway_to_toml", "designation_for_heading",
    "site_runway", "SITE_RUNWAY_NAME",
    "VANISHING_DIRECTION_inR", "STRIPES_BY_WIDTH", "MIN_BARS", "MAX_BARS",
]

#: Geometric tolerance (m) for "inside", "equal width" and "on the near edge line" checks.
TOL_M = 1e-9

MIN_BARS = 4
MAX_BARS = 16


class RunwayValueError(ValueError):
    """An invalid runway/marker/ILS value; ``field`` is the key relative to the object's own table.

    ``field`` is an attribute name (``heading_deg``), or for a marker a path such as
    ``bar[2].x_left_m``; the file loaders prefix it with the table (``runway.``, ``marker.``,
    ``ils.``) to name the key in a :class:`~datasets.errors.ConfigError`.
    """

    def __init__(self, field_name: str, reason: str) -> None:
        self.field = field_name
        self.reason = reason
        super().__init__(f"{field_name}: {reason}" if field_name else reason)


def _finite(name: str, value: Any) -> float:
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise RunwayValueError(name, f"must be a number, got {value!r}")
    try:
        num = float(value)
    except (TypeError, ValueError):
        raise RunwayValueError(name, f"must be a number, got {value!r}") from None
    if not math.isfinite(num):
        raise RunwayValueError(name, f"must be finite, got {num}")
    return num


def _readonly(arr: Any) -> F64:
    out = np.array(arr, dtype=np.float64)
    out.flags.writeable = False
    return out


def _prefixed(prefix: str, key: str) -> str:
    if not prefix:
        return key
    if not key:
        return prefix
    return f"{prefix}{key}" if key.startswith("[") else f"{prefix}.{key}"


#: Direction in R of the side lines (and of the bars' long edges): their vanishing point.
VANISHING_DIRECTION_inR: F64 = _readonly([0.0, 0.0, 1.0])


# ------------------------------------------------------------------------------------------------
# Threshold marker
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Bar:
    """One threshold bar: an axis-aligned rectangle on the runway surface (``Y_R = 0``).

    Attributes:
        x_left_m, x_right_m: lateral positions of its left and right edges in R, m
            (``x_left_m < x_right_m``).
        z_near_m, z_far_m: along-runway positions of its near and far edges in R, m
            (``z_near_m < z_far_m``).

    Raises:
        RunwayValueError (a ValueError) naming the field.
    """

    x_left_m: float
    x_right_m: float
    z_near_m: float
    z_far_m: float

    def __post_init__(self) -> None:
        for name in ("x_left_m", "x_right_m", "z_near_m", "z_far_m"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        if not self.x_left_m < self.x_right_m:
            raise RunwayValueError(
                "x_right_m",
                f"must be greater than x_left_m ({self.x_left_m}), got {self.x_right_m}",
            )
        if not self.z_near_m < self.z_far_m:
            raise RunwayValueError(
                "z_far_m", f"must be greater than z_near_m ({self.z_near_m}), got {self.z_far_m}"
            )

    @property
    def width_m(self) -> float:
        """Lateral size (along X_R), m."""
        return self.x_right_m - self.x_left_m

    @property
    def length_m(self) -> float:
        """Along-runway size (along Z_R), m."""
        return self.z_far_m - self.z_near_m

    @property
    def centre(self) -> F64:
        """Centre of the bar in R, ``(x, 0, z)``, m (a new array)."""
        return np.array(
            [0.5 * (self.x_left_m + self.x_right_m), 0.0, 0.5 * (self.z_near_m + self.z_far_m)]
        )

    def corners_inR_m(self) -> F64:
        """(4, 3) corners in R: near-left, near-right, far-right, far-left (counter-clockwise in
        the (x, z) plane, i.e. seen from above)."""
        return np.array([
            [self.x_left_m, 0.0, self.z_near_m],
            [self.x_right_m, 0.0, self.z_near_m],
            [self.x_right_m, 0.0, self.z_far_m],
            [self.x_left_m, 0.0, self.z_far_m],
        ])


@dataclass(frozen=True)
class Marker:
    """The threshold marker of one runway end: 4 to 16 bars, in R.

    Attributes:
        runway_width_m: width of the runway the marker is painted on, m; the key points are the
            runway corners ``(-W/2, 0, 0)`` and ``(+W/2, 0, 0)``.
        bars: the bars, sorted left to right, not overlapping (a positive gap between neighbours:
            touching bars would look like one), inside ``[-W/2, W/2]``, and all with their near
            edge on the line ``z = 0`` (that line defines the R origin).

    Raises:
        RunwayValueError (a ValueError) naming the key (``runway_width_m``, ``bar``,
        ``bar[3].x_left_m``, ...).
    """

    runway_width_m: float
    bars: tuple[Bar, ...]

    #: Direction of the side lines in R (the third key feature: their vanishing point).
    VANISHING_DIRECTION_inR: ClassVar[F64] = VANISHING_DIRECTION_inR

    def __post_init__(self) -> None:
        w = _finite("runway_width_m", self.runway_width_m)
        if w <= 0.0:
            raise RunwayValueError("runway_width_m", f"must be positive, got {w}")
        object.__setattr__(self, "runway_width_m", w)
        try:
            bars = tuple(self.bars)
        except TypeError:
            raise RunwayValueError("bar", f"must be a sequence of Bar, got {self.bars!r}") from None
        object.__setattr__(self, "bars", bars)
        for i, bar in enumerate(bars):
            if not isinstance(bar, Bar):
                raise RunwayValueError(f"bar[{i}]", f"must be a Bar, got {type(bar).__name__}")
        if not MIN_BARS <= len(bars) <= MAX_BARS:
            raise RunwayValueError(
                "bar", f"a marker has {MIN_BARS} to {MAX_BARS} bars, got {len(bars)}"
            )
        half = 0.5 * w
        for i, bar in enumerate(bars):
            if abs(bar.z_near_m) > TOL_M:
                raise RunwayValueError(
                    f"bar[{i}].z_near_m",
                    f"must be 0: every bar's near edge lies on the line z = 0 through the R origin "
                    f"(got {bar.z_near_m}; put the distance to the threshold in the runway's "
                    "marker_setback_m)",
                )
            if bar.x_left_m < -half - TOL_M:
                raise RunwayValueError(
                    f"bar[{i}].x_left_m",
                    f"{bar.x_left_m} is outside the runway (runway_width_m {w}: x >= {-half})",
                )
            if bar.x_right_m > half + TOL_M:
                raise RunwayValueError(
                    f"bar[{i}].x_right_m",
                    f"{bar.x_right_m} is outside the runway (runway_width_m {w}: x <= {half})",
                )
            if i > 0:
                prev = bars[i - 1]
                if bar.x_left_m <= prev.x_left_m:
                    raise RunwayValueError(
                        f"bar[{i}]", f"bars must be sorted left to right by x (bar[{i - 1}] starts "
                        f"at x = {prev.x_left_m}, bar[{i}] at x = {bar.x_left_m})",
                    )
                if bar.x_left_m <= prev.x_right_m:
                    raise RunwayValueError(
                        f"bar[{i}].x_left_m",
                        f"bar[{i}] (x_left_m {bar.x_left_m}) overlaps or touches bar[{i - 1}] "
                        f"(x_right_m {prev.x_right_m}); bars need a gap between them",
                    )

    # --- derived geometry -----------------------------------------------------------------------
    @property
    def n_bars(self) -> int:
        return len(self.bars)

    @property
    def span_m(self) -> float:
        """Lateral extent from the left edge of the first bar to the right edge of the last, m."""
        return self.bars[-1].x_right_m - self.bars[0].x_left_m

    @property
    def far_z_m(self) -> float:
        """Largest ``z_far_m`` of the bars: where the marker ends along the runway, m."""
        return max(b.z_far_m for b in self.bars)

    def corners_inR_m(self) -> F64:
        """(N, 4, 3) bar corners in R, per bar near-left, near-right, far-right, far-left."""
        return np.stack([b.corners_inR_m() for b in self.bars])

    def key_points_inR_m(self) -> F64:
        """(2, 3) left ``(-W/2, 0, 0)`` and right ``(+W/2, 0, 0)`` runway corners on the line
        through the near edges of the bars (the key image features of ``VisionFix.uv_key_px``)."""
        half = 0.5 * self.runway_width_m
        return np.array([[-half, 0.0, 0.0], [half, 0.0, 0.0]])

    def ratios_wd(self) -> F64:
        """(N-1,) ratios ``R_WD = distance / width`` of consecutive bars (seed paper, 3.2).

        ``distance`` is between the centres of bars i and i+1; ``width`` is the mean of their two
        widths (convention: the paper does not say which width; the mean is symmetric in i, i+1).
        """
        xc = np.array([0.5 * (b.x_left_m + b.x_right_m) for b in self.bars])
        w = np.array([b.width_m for b in self.bars])
        return np.diff(xc) / (0.5 * (w[:-1] + w[1:]))


class MarkingStandard(enum.Enum):
    """Which standard :func:`standard_marker` follows."""

    ICAO = "icao"  # ICAO Annex 14 (values UNVERIFIED in markings.md)
    FAA = "faa"  # FAA AC 150/5340-1 configuration B (VERIFIED in markings.md)

    @property
    def setback_m(self) -> float:
        """Distance from the threshold to the near end of the stripes, m (ICAO 6 m, FAA 6.1 m)."""
        return _STANDARD_DIMS[self][4]


# (stripe width, gap, centre gap, stripe length, setback from the threshold), m
_STANDARD_DIMS: dict[MarkingStandard, tuple[float, float, float, float, float]] = {
    MarkingStandard.ICAO: (1.8, 1.8, 3.6, 30.0, 6.0),
    MarkingStandard.FAA: (1.75, 1.75, 3.5, 45.7, 6.1),
}

#: (runway width m, number of stripes) of FAA AIM table 2-3-2 / ICAO Annex 14.
STRIPES_BY_WIDTH: tuple[tuple[float, int], ...] = (
    (18.0, 4), (23.0, 6), (30.0, 8), (45.0, 12), (60.0, 16),
)


def stripes_for_width(runway_width_m: float) -> int:
    """Number of threshold stripes for a runway width: the row of the largest table width that
    is <= the runway width.

    Raises:
        ValueError: width below 18 m (no standard marking) or not finite.
    """
    w = _finite("runway_width_m", runway_width_m)
    rows = [n for width, n in STRIPES_BY_WIDTH if width <= w]
    if not rows:
        raise RunwayValueError(
            "runway_width_m", f"no standard threshold marking for a runway narrower than "
            f"{STRIPES_BY_WIDTH[0][0]} m (got {w} m): give the bars explicitly",
        )
    return rows[-1]


def standard_marker(
    runway_width_m: float, standard: MarkingStandard = MarkingStandard.ICAO
) -> Marker:
    """The standard threshold marking of a runway of the given width, in R (bars from z = 0).

    Stripe count from :data:`STRIPES_BY_WIDTH`; FAA: 1.75 m stripes and gaps, 3.5 m centre gap,
    45.7 m long (span = N x 3.5 m); ICAO: 1.8 m stripes and gaps, double 3.6 m gap at the centre
    line, 30 m long (span = N x 3.6 m). The distance from the threshold (``standard.setback_m``)
    belongs to the runway (``Runway.marker_setback_m``). Coordinates are rounded to 1e-6 m so that
    they read back from a file exactly.

    Raises:
        ValueError: runway narrower than 18 m.
    """
    standard = MarkingStandard(standard)
    n = stripes_for_width(runway_width_m)
    stripe, gap, centre_gap, length, _ = _STANDARD_DIMS[standard]
    right = []
    for k in range(n // 2):
        x0 = 0.5 * centre_gap + k * (stripe + gap)
        right.append((round(x0, 6), round(x0 + stripe, 6)))
    left = [(-x1, -x0) for x0, x1 in reversed(right)]
    bars = tuple(Bar(x0, x1, 0.0, length) for x0, x1 in left + right)
    return Marker(float(runway_width_m), bars)


# ------------------------------------------------------------------------------------------------
# Painted markings (for the image renderer)
# ------------------------------------------------------------------------------------------------
class MarkKind(enum.Enum):
    THRESHOLD_BAR = "threshold_bar"
    THRESHOLD_LINE = "threshold_line"
    SIDE_LINE = "side_line"
    CENTRE_LINE = "centre_line"
    DESIGNATION = "designation"
    AIMING_POINT = "aiming_point"
    TOUCHDOWN_ZONE = "touchdown_zone"


@dataclass(frozen=True, eq=False)
class PaintedMark:
    """One white painted polygon on the runway surface.

    Attributes:
        kind: what it is.
        polygon_xz_m: (K, 2) vertices ``(x, z)`` in R, m, counter-clockwise in the (x, z) plane
            (positive shoelace area; with X right and Z forward that is counter-clockwise seen from
            above). Read-only.
    """

    kind: MarkKind
    polygon_xz_m: F64

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", MarkKind(self.kind))
        poly = np.array(self.polygon_xz_m, dtype=np.float64)
        if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
            raise ValueError(
                f"PaintedMark.polygon_xz_m must have shape (K>=3, 2), got {poly.shape}"
            )
        if not np.all(np.isfinite(poly)):
            raise ValueError("PaintedMark.polygon_xz_m must be finite")
        poly.flags.writeable = False
        object.__setattr__(self, "polygon_xz_m", poly)
        if self.area_m2 <= 0.0:
            raise ValueError(
                "PaintedMark.polygon_xz_m must be counter-clockwise with positive area"
            )

    @classmethod
    def rectangle(cls, kind: MarkKind, x0: float, x1: float, z0: float, z1: float) -> PaintedMark:
        """Axis-aligned rectangle ``[x0, x1] x [z0, z1]`` (``x0 < x1``, ``z0 < z1``)."""
        return cls(kind, np.array([[x0, z0], [x1, z0], [x1, z1], [x0, z1]]))

    @property
    def area_m2(self) -> float:
        """Signed (shoelace) area, m^2: positive for a counter-clockwise polygon."""
        x, z = self.polygon_xz_m[:, 0], self.polygon_xz_m[:, 1]
        return float(0.5 * np.sum(x * np.roll(z, -1) - np.roll(x, -1) * z))

    def polygon_inR_m(self) -> F64:
        """(K, 3) vertices in R (``y = 0``)."""
        p = self.polygon_xz_m
        return np.column_stack([p[:, 0], np.zeros(len(p)), p[:, 1]])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PaintedMark):
            return NotImplemented
        return self.kind == other.kind and np.array_equal(self.polygon_xz_m, other.polygon_xz_m)

    __hash__ = None  # type: ignore[assignment]


# Side stripes (ICAO Annex 14 / FAA): 0.9 m wide, 0.45 m on runways narrower than 30 m, outer edge
# on the runway edge.
SIDE_LINE_WIDTH_M = 0.9
SIDE_LINE_WIDTH_NARROW_M = 0.45
NARROW_RUNWAY_WIDTH_M = 30.0
# Convention: the smallest lateral gap we keep between two different marks; a side line that
# would come closer than this to a threshold bar is interrupted alongside the marker and starts
# SIDE_LINE_RESTART_M after its far end (otherwise both would merge into one white blob).
MARK_CLEARANCE_M = 0.5
SIDE_LINE_RESTART_M = 3.0
# Threshold line: a transverse stripe at the threshold across the full width, 1.8 m wide (ICAO
# minimum for a transverse stripe). Convention: painted only where the marker is set back by at
# least twice that (line + an equally wide dark gap), so it never merges with the bars' near edges
# (Septfonds, setback 0, has none).
THRESHOLD_LINE_WIDTH_M = 1.8
# Centre line: 30 m stripes, 20 m gaps, 0.45 m wide; convention: the first stripe starts one gap
# after the far edge of the designation and only whole stripes are painted before the runway end.
CENTRE_LINE_STRIPE_M = 30.0
CENTRE_LINE_GAP_M = 20.0
CENTRE_LINE_WIDTH_M = 0.45
# Designation: digits 9 m tall and 3 m wide, centred 12 m after the far end of the bars.
DIGIT_HEIGHT_M = 9.0
DIGIT_WIDTH_M = 3.0
DESIGNATION_OFFSET_M = 12.0
DIGIT_SPACING_M = 1.5  # convention: gap between the two digits
DIGIT_STROKE_M = 0.9  # convention: stroke width of our block font
LETTER_ROW_GAP_M = 3.0  # convention: gap between the letter row (nearer) and the number row
# Touchdown zone (ICAO): pairs every 150 m from 150 m after the threshold, 22.5 m x 3 m, the pair
# count from the landing distance available; pairs within 50 m of the aiming point are left out.
TDZ_SPACING_M = 150.0
TDZ_LENGTH_M = 22.5
TDZ_WIDTH_M = 3.0
TDZ_INNER_EDGE_M = 9.0  # lateral position of the inner edge on wide runways
TDZ_AIMING_POINT_CLEARANCE_M = 50.0
_TDZ_PAIRS = ((0.0, 1), (900.0, 2), (1200.0, 3), (1500.0, 4), (2400.0, 6))  # (LDA >=, pairs)
# Aiming point (EASA CS ADR-DSN.L.540 table): (LDA >=, start from threshold, stripe length, stripe
# width, lateral spacing between the inner sides). Convention: where the table gives a range we
# take its lower end (length 30-45 -> 30, 45-60 -> 45, width 6-10 -> 6, spacing 18-22.5 -> 18).
_AIMING_POINT = (
    (0.0, 150.0, 30.0, 4.0, 6.0),
    (800.0, 250.0, 30.0, 6.0, 9.0),
    (1200.0, 300.0, 45.0, 6.0, 18.0),
    (2400.0, 400.0, 45.0, 6.0, 18.0),
)

# Block font: 3 columns x 5 rows; '#' is painted. Column widths (stroke, 3 - 2 stroke, stroke),
# row heights (stroke, h, stroke, h, stroke) with 3 strokes + 2 h = 9 m. Each run of painted cells
# becomes one rectangle, merged downwards with identical runs of the rows below (one rectangle per
# stroke). Convention: the letter of parallel runways (L, C, R) is drawn in the same font.
_GLYPHS: dict[str, tuple[str, str, str, str, str]] = {
    "0": ("###", "#.#", "#.#", "#.#", "###"),
    "1": (".#.", ".#.", ".#.", ".#.", ".#."),
    "2": ("###", "..#", "###", "#..", "###"),
    "3": ("###", "..#", "###", "..#", "###"),
    "4": ("#.#", "#.#", "###", "..#", "..#"),
    "5": ("###", "#..", "###", "..#", "###"),
    "6": ("###", "#..", "###", "#.#", "###"),
    "7": ("###", "..#", "..#", "..#", "..#"),
    "8": ("###", "#.#", "###", "#.#", "###"),
    "9": ("###", "#.#", "###", "..#", "###"),
    "L": ("#..", "#..", "#..", "#..", "###"),
    "C": ("###", "#..", "#..", "#..", "###"),
    "R": ("##.", "#.#", "##.", "#.#", "#.#"),
}

_DESIGNATION_RE = re.compile(r"^(0[1-9]|[12][0-9]|3[0-6])([LCR]?)$")


def _glyph_rects(ch: str, x0: float, z0: float) -> list[tuple[float, float, float, float]]:
    """Rectangles ``(x0, x1, z0, z1)`` of one glyph whose lower-left corner (nearest the
    threshold, leftmost seen from the approach) is at ``(x0, z0)``. Glyphs read upright from the
    approach: up on the glyph is +Z, right is +X."""
    t = DIGIT_STROKE_M
    h = 0.5 * (DIGIT_HEIGHT_M - 3.0 * t)
    cols = (0.0, t, DIGIT_WIDTH_M - t, DIGIT_WIDTH_M)
    top = DIGIT_HEIGHT_M
    rows = (top, top - t, top - t - h, top - 2 * t - h, t, 0.0)  # edges, top to bottom
    bitmap = _GLYPHS[ch]
    open_runs: dict[tuple[int, int], int] = {}
    done: list[tuple[int, int, int, int]] = []
    for r, row in enumerate(bitmap + ("...",)):
        runs = set()
        c = 0
        while c < 3:
            if row[c] == "#":
                start = c
                while c < 3 and row[c] == "#":
                    c += 1
                runs.add((start, c))
            else:
                c += 1
        for key in sorted(open_runs):
            if key not in runs:
                done.append((key[0], key[1], open_runs.pop(key), r))
        for key in sorted(runs):
            open_runs.setdefault(key, r)
    return [
        (x0 + cols[c0], x0 + cols[c1], z0 + rows[r1], z0 + rows[r0]) for c0, c1, r0, r1 in done
    ]


def _split_designation(designation: str) -> tuple[str, str]:
    """(number, letter) of a designation such as ``"09L"``; the letter may be empty."""
    m = _DESIGNATION_RE.match(designation)
    if m is None:
        raise RunwayValueError(
            "designation", f"must be '01' to '36' with an optional L, C or R, got {designation!r}"
        )
    return m.group(1), m.group(2)


def designation_for_heading(heading_deg: float) -> str:
    """Runway number of a heading: ``round(heading / 10)`` written with two digits, 0 -> 36.

    (Real designations use the magnetic heading; with only the true heading at hand we use it.)
    """
    n = int(math.floor(heading_deg / 10.0 + 0.5)) % 36
    return f"{36 if n == 0 else n:02d}"


# ------------------------------------------------------------------------------------------------
# ILS
# ------------------------------------------------------------------------------------------------
#: Localizer DDM at the edge of the half course sector (ICAO Annex 10: 0.155).
LOC_DDM_AT_HALF_SECTOR = 0.155
#: Glide-slope DDM at ``GS_HALF_SECTOR_FRACTION`` x glide path angle off the path (0.0875).
GS_DDM_AT_HALF_SECTOR = 0.0875
GS_HALF_SECTOR_FRACTION = 0.12
#: Both DDMs are linear in angle and clipped to +-DDM_SATURATION.
DDM_SATURATION = 0.4


@dataclass(frozen=True)
class IlsGeometry:
    """Localizer and glide-slope antennas of one runway end, in R, with a linear DDM model.

    Both antennas sit on the runway surface plane (height 0): the localizer on the centre line
    ``localizer_beyond_end_m`` beyond the runway end; the glide-slope antenna ``gs_setback_m``
    after the threshold and ``gs_offset_m`` to the side (positive = right, +X).

    Angles (radians):
      * localizer: ``alpha = atan2(x, z_loc - z)`` at the localizer antenna (positive right of
        the course line seen from the approach);
        ``ddm = 0.155 alpha / alpha_half``, ``alpha_half = atan((course_width / 2) /
        (z_loc - z_threshold))`` (so 0.155 at +-course_width/2 lateral at the threshold).
      * glide slope: ``epsilon = atan2(-y, hypot(x - x_gs, z - z_gs)) - theta``, the elevation
        seen from the glide-slope antenna minus the glide path angle (positive above the path);
        ``ddm = 0.0875 epsilon / (0.12 theta)``.
    Sign convention (ours, as :class:`datasets.records.IlsDeviation`): localizer DDM > 0 right of
    course (fly left), glide-slope DDM > 0 above the path (fly down). Both clipped to +-0.4.

    Attributes:
        threshold_z_m, end_z_m: Z_R of the threshold and of the runway end, m (from the runway;
            use :meth:`Runway.with_ils` to build one for a runway).
        localizer_beyond_end_m: localizer antenna distance beyond the runway end, m (default 300).
        gs_setback_m: glide-slope antenna distance after the threshold along Z_R, m (default 300).
        gs_offset_m: glide-slope antenna lateral offset along X_R, m (default 120; negative = left).
        glide_path_deg: glide path angle theta, degrees (default 3).
        course_width_at_threshold_m: full localizer course sector width at the threshold, m
            (default 210).

    Raises:
        RunwayValueError (a ValueError) naming the field.
    """

    threshold_z_m: float
    end_z_m: float
    localizer_beyond_end_m: float = 300.0
    gs_setback_m: float = 300.0
    gs_offset_m: float = 120.0
    glide_path_deg: float = 3.0
    course_width_at_threshold_m: float = 210.0

    #: Parameters that a runway file's ``[ils]`` table may set.
    PARAMETERS: ClassVar[tuple[str, ...]] = (
        "localizer_beyond_end_m", "gs_setback_m", "gs_offset_m", "glide_path_deg",
        "course_width_at_threshold_m",
    )

    def __post_init__(self) -> None:
        for name in ("threshold_z_m", "end_z_m") + self.PARAMETERS:
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        if not self.end_z_m > self.threshold_z_m:
            raise RunwayValueError("end_z_m", "the runway end must lie after the threshold")
        if self.localizer_beyond_end_m < 0.0:
            raise RunwayValueError(
                "localizer_beyond_end_m", f"must be >= 0, got {self.localizer_beyond_end_m}"
            )
        if not 0.0 <= self.gs_setback_m <= self.end_z_m - self.threshold_z_m:
            raise RunwayValueError(
                "gs_setback_m", f"must lie on the runway (0 to {self.end_z_m - self.threshold_z_m}"
                f" m after the threshold), got {self.gs_setback_m}",
            )
        if not 0.0 < self.glide_path_deg <= 10.0:
            raise RunwayValueError(
                "glide_path_deg", f"must be in (0, 10], got {self.glide_path_deg}"
            )
        if self.course_width_at_threshold_m <= 0.0:
            raise RunwayValueError(
                "course_width_at_threshold_m",
                f"must be positive, got {self.course_width_at_threshold_m}",
            )

    # --- antennas and sectors -------------------------------------------------------------------
    @property
    def p_LOCinR_m(self) -> F64:
        """Localizer antenna in R, m."""
        return np.array([0.0, 0.0, self.end_z_m + self.localizer_beyond_end_m])

    @property
    def p_GSinR_m(self) -> F64:
        """Glide-slope antenna in R, m."""
        return np.array([self.gs_offset_m, 0.0, self.threshold_z_m + self.gs_setback_m])

    @property
    def glide_path_rad(self) -> float:
        return math.radians(self.glide_path_deg)

    @property
    def loc_half_sector_rad(self) -> float:
        """Localizer half-sector angle: ``atan((course_width / 2) / (z_loc - z_threshold))``."""
        d = self.end_z_m + self.localizer_beyond_end_m - self.threshold_z_m
        return math.atan2(0.5 * self.course_width_at_threshold_m, d)

    @property
    def gs_half_sector_rad(self) -> float:
        """Glide-slope half sector: 0.12 x the glide path angle."""
        return GS_HALF_SECTOR_FRACTION * self.glide_path_rad

    # --- angles and DDM -------------------------------------------------------------------------
    def localizer_angle_rad(self, p_inR_m: ArrayLike) -> F64:
        """(...) lateral angle ``atan2(x, z_loc - z)`` of (..., 3) points, from the localizer."""
        p = _points3(p_inR_m)
        z_loc = self.end_z_m + self.localizer_beyond_end_m
        return np.arctan2(p[..., 0], z_loc - p[..., 2])

    def glideslope_angle_rad(self, p_inR_m: ArrayLike) -> F64:
        """(...) angle above the glide path: ``atan2(-y, hypot(x - x_gs, z - z_gs)) - theta``."""
        p = _points3(p_inR_m)
        gs = self.p_GSinR_m
        horiz = np.hypot(p[..., 0] - gs[0], p[..., 2] - gs[2])
        return np.arctan2(-p[..., 1], horiz) - self.glide_path_rad

    def localizer_ddm(self, p_inR_m: ArrayLike) -> F64:
        """(...) localizer DDM of points (..., 3) in R: > 0 right of course (fly left), clipped."""
        ddm = LOC_DDM_AT_HALF_SECTOR * self.localizer_angle_rad(p_inR_m) / self.loc_half_sector_rad
        return np.clip(ddm, -DDM_SATURATION, DDM_SATURATION)

    def glideslope_ddm(self, p_inR_m: ArrayLike) -> F64:
        """(...) glide-slope DDM of points (..., 3) in R: > 0 above the path (fly down), clipped."""
        ddm = GS_DDM_AT_HALF_SECTOR * self.glideslope_angle_rad(p_inR_m) / self.gs_half_sector_rad
        return np.clip(ddm, -DDM_SATURATION, DDM_SATURATION)

    def glidepath_height_m(self, z_R_m: ArrayLike, x_R_m: ArrayLike = 0.0) -> F64:
        """Height above the runway plane (``-Y_R``) of the nominal glide path (DDM 0) at ``z_R_m``
        and lateral ``x_R_m`` (default the centre line):
        ``tan(theta) hypot(x - x_gs, z - z_gs)``."""
        gs = self.p_GSinR_m
        z = np.asarray(z_R_m, dtype=float)
        x = np.asarray(x_R_m, dtype=float)
        return math.tan(self.glide_path_rad) * np.hypot(x - gs[0], z - gs[2])

    @property
    def threshold_crossing_height_m(self) -> float:
        """Height of the nominal glide path over the threshold on the centre line, m."""
        return float(self.glidepath_height_m(self.threshold_z_m))


def _points3(value: ArrayLike) -> F64:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {arr.shape}")
    return arr


# ------------------------------------------------------------------------------------------------
# Runway
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Runway:
    """One runway end (landing direction), its threshold marker and optional ILS.

    Attributes:
        name: identifier (non-empty).
        threshold_lat_deg, threshold_lon_deg: WGS84 position of the middle of the threshold
            line, degrees.
        elevation_m: threshold elevation above mean sea level (the geoid), m.
        geoid_undulation_m: geoid height above the WGS84 ellipsoid there, m (default 0); the
            ellipsoid height of the threshold is ``elevation_m + geoid_undulation_m``.
        heading_deg: true heading of the landing direction, degrees in [0, 360).
        length_m: paved length from the threshold to the runway end, m.
        width_m: runway width, m (equal to ``marker.runway_width_m``).
        marker: the threshold marker, in R.
        marker_setback_m: distance from the threshold line to the near edge of the bars, m (>= 0).
        designation: runway number, ``"01"`` to ``"36"`` with an optional ``L``/``C``/``R``;
            empty (default) means :func:`designation_for_heading` of the true heading.
        ils: ILS geometry (its ``threshold_z_m``/``end_z_m`` must be this runway's), or None.

    Raises:
        RunwayValueError (a ValueError) naming the field (``marker`` for a marker/runway
        mismatch, ``ils`` for an ILS built for another runway).
    """

    name: str
    threshold_lat_deg: float
    threshold_lon_deg: float
    elevation_m: float
    geoid_undulation_m: float = 0.0
    heading_deg: float
    length_m: float
    width_m: float
    marker: Marker
    marker_setback_m: float
    designation: str = ""
    ils: IlsGeometry | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise RunwayValueError("name", f"must be a non-empty string, got {self.name!r}")
        for name in ("threshold_lat_deg", "threshold_lon_deg", "elevation_m", "geoid_undulation_m",
                     "heading_deg", "length_m", "width_m", "marker_setback_m"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        if not -90.0 <= self.threshold_lat_deg <= 90.0:
            raise RunwayValueError(
                "threshold_lat_deg", f"must be in [-90, 90], got {self.threshold_lat_deg}"
            )
        if not -180.0 <= self.threshold_lon_deg <= 180.0:
            raise RunwayValueError(
                "threshold_lon_deg", f"must be in [-180, 180], got {self.threshold_lon_deg}"
            )
        if not 0.0 <= self.heading_deg < 360.0:
            raise RunwayValueError("heading_deg", f"must be in [0, 360), got {self.heading_deg}")
        for name in ("length_m", "width_m"):
            if getattr(self, name) <= 0.0:
                raise RunwayValueError(name, f"must be positive, got {getattr(self, name)}")
        if self.marker_setback_m < 0.0:
            raise RunwayValueError("marker_setback_m", f"must be >= 0, got {self.marker_setback_m}")
        if not isinstance(self.marker, Marker):
            raise RunwayValueError("marker", f"must be a Marker, got {type(self.marker).__name__}")
        if abs(self.marker.runway_width_m - self.width_m) > TOL_M:
            raise RunwayValueError(
                "marker", f"the marker is for a {self.marker.runway_width_m} m wide runway but "
                f"width_m is {self.width_m}",
            )
        if self.marker_setback_m + self.marker.far_z_m > self.length_m + TOL_M:
            raise RunwayValueError(
                "length_m", f"{self.length_m} m is too short for the marker (setback "
                f"{self.marker_setback_m} m + bars {self.marker.far_z_m} m long)",
            )
        designation = self.designation
        if not isinstance(designation, str):
            raise RunwayValueError("designation", f"must be a string, got {designation!r}")
        if designation == "":
            designation = designation_for_heading(self.heading_deg)
        _split_designation(designation)
        object.__setattr__(self, "designation", designation)
        if self.ils is not None:
            if not isinstance(self.ils, IlsGeometry):
                raise RunwayValueError(
                    "ils", f"must be an IlsGeometry, got {type(self.ils).__name__}"
                )
            if (abs(self.ils.threshold_z_m - self.threshold_z_m) > TOL_M
                    or abs(self.ils.end_z_m - self.end_z_m) > TOL_M):
                raise RunwayValueError(
                    "ils", "the ILS geometry was built for another runway (threshold_z_m/end_z_m "
                    "differ); use Runway.with_ils",
                )

    # --- frames ---------------------------------------------------------------------------------
    @property
    def heading_rad(self) -> float:
        return math.radians(self.heading_deg)

    @property
    def threshold_height_m(self) -> float:
        """Ellipsoid (WGS84) height of the threshold, m."""
        return self.elevation_m + self.geoid_undulation_m

    @cached_property
    def frame(self) -> LocalFrame:
        """Local frames N and R anchored at the R origin: the threshold moved ``marker_setback_m``
        along the heading (in the threshold's tangent plane), at the threshold's ellipsoid
        height.

        The heading of this frame is the direction, at the origin, of the line from the threshold
        (it differs from ``heading_deg`` by the meridian convergence over the setback, 1e-6 rad
        for 6 m at 45 deg latitude), so the threshold lies on the Z_R axis at ``-marker_setback_m``.
        """
        at_threshold = LocalFrame(
            self.threshold_lat_deg, self.threshold_lon_deg, self.threshold_height_m,
            self.heading_rad,
        )
        if self.marker_setback_m == 0.0:
            return at_threshold
        lat, lon, _ = at_threshold.runway_to_geodetic([0.0, 0.0, self.marker_setback_m])
        origin = LocalFrame(float(lat), float(lon), self.threshold_height_m, 0.0)
        n, e, _ = origin.geodetic_to_ned(
            self.threshold_lat_deg, self.threshold_lon_deg, self.threshold_height_m
        )
        heading = math.atan2(-float(e), -float(n)) % (2.0 * math.pi)
        return LocalFrame(origin.lat_deg, origin.lon_deg, origin.height_m, heading)

    # --- geometry in R --------------------------------------------------------------------------
    @property
    def threshold_z_m(self) -> float:
        """Z_R of the threshold line: ``-marker_setback_m``."""
        return 0.0 - self.marker_setback_m  # 0.0 - x: never -0.0

    @property
    def end_z_m(self) -> float:
        """Z_R of the far end of the runway: ``threshold_z_m + length_m``."""
        return self.threshold_z_m + self.length_m

    @property
    def landing_distance_available_m(self) -> float:
        """Landing distance available, m: from the threshold to the runway end (``length_m``;
        no displaced threshold or stopway is modelled)."""
        return self.length_m

    def outline_inR_m(self) -> F64:
        """(4, 3) corners of the paved runway in R: near-left, near-right, far-right, far-left."""
        half = 0.5 * self.width_m
        z0, z1 = self.threshold_z_m, self.end_z_m
        return np.array([[-half, 0.0, z0], [half, 0.0, z0], [half, 0.0, z1], [-half, 0.0, z1]])

    def with_ils(self, **params: float) -> Runway:
        """This runway with an ILS (parameters of :class:`IlsGeometry`, defaults otherwise)."""
        return replace(self, ils=IlsGeometry(self.threshold_z_m, self.end_z_m, **params))

    # --- painted markings -----------------------------------------------------------------------
    @property
    def side_line_width_m(self) -> float:
        """Width of the side lines: 0.9 m, or 0.45 m on runways narrower than 30 m."""
        if self.width_m < NARROW_RUNWAY_WIDTH_M:
            return SIDE_LINE_WIDTH_NARROW_M
        return SIDE_LINE_WIDTH_M

    def painted_marks(self) -> tuple[PaintedMark, ...]:
        """Every white mark painted on this runway end, for the image renderer, in R.

        In order: threshold bars (one per bar), threshold line (only with a setback >= 3.6 m), the
        two side lines, the designation (one rectangle per stroke), aiming point, touchdown-zone
        pairs, centre-line stripes. All are axis-aligned rectangles inside :meth:`outline_inR_m`
        that do not overlap (the threshold line and the side lines touch, as painted); a group
        (the designation, a pair, a stripe) that does not fit on the runway or would overlap an
        earlier mark is left out. Only this landing direction is painted (no reciprocal
        threshold at the far end).
        """
        half = 0.5 * self.width_m
        side_w = self.side_line_width_m
        lat_limit = half - side_w - MARK_CLEARANCE_M  # outermost x for marks between side lines
        z_thr, z_end = self.threshold_z_m, self.end_z_m
        far = self.marker.far_z_m
        K = MarkKind
        groups: list[list[tuple[MarkKind, float, float, float, float]]] = []

        groups += [[(K.THRESHOLD_BAR, b.x_left_m, b.x_right_m, b.z_near_m, b.z_far_m)]
                   for b in self.marker.bars]

        side_z0 = z_thr
        if self.marker_setback_m >= 2.0 * THRESHOLD_LINE_WIDTH_M:
            side_z0 = z_thr + THRESHOLD_LINE_WIDTH_M
            groups.append([(K.THRESHOLD_LINE, -half, half, z_thr, side_z0)])
        outer_bar = max(max(-b.x_left_m, b.x_right_m) for b in self.marker.bars)
        if outer_bar > half - side_w - MARK_CLEARANCE_M:  # interrupted alongside the marker
            side_z0 = far + SIDE_LINE_RESTART_M
        if side_z0 < z_end:
            groups.append([(K.SIDE_LINE, -half, -half + side_w, side_z0, z_end)])
            groups.append([(K.SIDE_LINE, half - side_w, half, side_z0, z_end)])

        # Designation: the letter row (if any) nearest the threshold, centred 12 m after the bars;
        # the number row after it.
        number, letter = _split_designation(self.designation)
        row_z0 = far + DESIGNATION_OFFSET_M - 0.5 * DIGIT_HEIGHT_M
        rows = ([letter] if letter else []) + [number]
        designation: list[tuple[MarkKind, float, float, float, float]] = []
        for text in rows:
            width = len(text) * DIGIT_WIDTH_M + (len(text) - 1) * DIGIT_SPACING_M
            for i, ch in enumerate(text):
                x0 = -0.5 * width + i * (DIGIT_WIDTH_M + DIGIT_SPACING_M)
                designation += [(K.DESIGNATION, *r) for r in _glyph_rects(ch, x0, row_z0)]
            row_z0 += DIGIT_HEIGHT_M + LETTER_ROW_GAP_M
        designation_end = row_z0 - LETTER_ROW_GAP_M
        groups.append(designation)

        # Aiming point and touchdown zone, from the landing distance available.
        lda = self.landing_distance_available_m
        col = max(i for i, row in enumerate(_AIMING_POINT) if lda >= row[0])
        _, start, length, _, _ = _AIMING_POINT[col]
        lateral = [row for row in _AIMING_POINT[: col + 1] if 0.5 * row[4] + row[3] <= lat_limit]
        if lateral:  # convention: the widest column of the table at most this LDA that fits
            _, _, _, aim_w, aim_spacing = lateral[-1]
            inner = 0.5 * aim_spacing
            aim_z = (z_thr + start, z_thr + start + length)
            groups.append([(K.AIMING_POINT, -inner - aim_w, -inner, *aim_z),
                           (K.AIMING_POINT, inner, inner + aim_w, *aim_z)])
            # TDZ inner edge 9 m from the centre line where that fits, else the aiming point's
            # spacing (ICAO: the TDZ spacing equals the aiming point's where one is painted).
            tdz_inner = TDZ_INNER_EDGE_M if TDZ_INNER_EDGE_M + TDZ_WIDTH_M <= lat_limit else inner
            n_pairs = max(n for lo, n in _TDZ_PAIRS if lda >= lo)
            for k in range(1, n_pairs + 1):
                z0 = z_thr + k * TDZ_SPACING_M
                z1 = z0 + TDZ_LENGTH_M
                gap = max(aim_z[0] - z1, z0 - aim_z[1])
                if gap < TDZ_AIMING_POINT_CLEARANCE_M:
                    continue
                groups.append([(K.TOUCHDOWN_ZONE, -tdz_inner - TDZ_WIDTH_M, -tdz_inner, z0, z1),
                               (K.TOUCHDOWN_ZONE, tdz_inner, tdz_inner + TDZ_WIDTH_M, z0, z1)])

        z0 = designation_end + CENTRE_LINE_GAP_M
        hw = 0.5 * CENTRE_LINE_WIDTH_M
        while z0 + CENTRE_LINE_STRIPE_M <= z_end:
            groups.append([(K.CENTRE_LINE, -hw, hw, z0, z0 + CENTRE_LINE_STRIPE_M)])
            z0 += CENTRE_LINE_STRIPE_M + CENTRE_LINE_GAP_M

        return tuple(
            PaintedMark.rectangle(*rect) for rect in _fit_groups(groups, half, z_thr, z_end)
        )


def _fit_groups(
    groups: list[list[tuple[MarkKind, float, float, float, float]]],
    half: float, z_thr: float, z_end: float,
) -> list[tuple[MarkKind, float, float, float, float]]:
    """Keep, in order, each group whose rectangles lie on the runway and overlap no kept one."""
    kept: list[tuple[MarkKind, float, float, float, float]] = []
    for group in groups:
        ok = all(
            -half - TOL_M <= x0 and x1 <= half + TOL_M
            and z_thr - TOL_M <= z0 and z1 <= z_end + TOL_M
            for _, x0, x1, z0, z1 in group
        ) and not any(
            min(a[2], b[2]) - max(a[1], b[1]) > TOL_M and min(a[4], b[4]) - max(a[3], b[3]) > TOL_M
            for a in group for b in kept
        )
        if ok:
            kept += group
    return kept


# ------------------------------------------------------------------------------------------------
# File formats
# ------------------------------------------------------------------------------------------------
_Float = Annotated[float, pydantic.Field(strict=True)]
_Str = Annotated[str, pydantic.Field(strict=True)]

#: ``marker = "..."`` values that generate the standard marking from the runway width.
STANDARD_MARKER_NAMES: dict[str, MarkingStandard] = {
    "standard-icao": MarkingStandard.ICAO,
    "standard-faa": MarkingStandard.FAA,
}


class BarTable(config.Schema):
    """One ``[[bar]]``: names and units as in :class:`Bar`."""

    x_left_m: _Float
    x_right_m: _Float
    z_near_m: _Float
    z_far_m: _Float


class MarkerFile(config.Schema):
    """A marker TOML file, or the ``[marker]`` table of a runway file."""

    runway_width_m: _Float
    bar: list[BarTable]


class RunwayTable(config.Schema):
    """``[runway]`` of a runway file: names and units as in :class:`Runway`."""

    name: _Str
    threshold_lat_deg: _Float
    threshold_lon_deg: _Float
    elevation_m: _Float
    geoid_undulation_m: _Float = 0.0
    heading_deg: _Float
    length_m: _Float
    width_m: _Float
    marker_setback_m: _Float
    designation: _Str = ""
    marker: _Str | None = None


class IlsTable(config.Schema):
    """``[ils]`` of a runway file: the :class:`IlsGeometry` parameters (defaults where absent)."""

    localizer_beyond_end_m: _Float = 300.0
    gs_setback_m: _Float = 300.0
    gs_offset_m: _Float = 120.0
    glide_path_deg: _Float = 3.0
    course_width_at_threshold_m: _Float = 210.0


class RunwayFile(config.Schema):
    """A runway TOML file (``docs/formats/runway.md``)."""

    runway: RunwayTable
    marker: MarkerFile | None = None
    ils: IlsTable | None = None


def _marker_from_table(source: str, spec: MarkerFile, prefix: str) -> Marker:
    bars = []
    for i, b in enumerate(spec.bar):
        try:
            bars.append(Bar(b.x_left_m, b.x_right_m, b.z_near_m, b.z_far_m))
        except RunwayValueError as exc:
            key = _prefixed(prefix, f"bar[{i}].{exc.field}")
            raise ConfigError(source, key, exc.reason) from None
    try:
        return Marker(spec.runway_width_m, tuple(bars))
    except RunwayValueError as exc:
        raise ConfigError(source, _prefixed(prefix, exc.field), exc.reason) from None


def load_marker(name_or_path: str | Path) -> Marker:
    """Load a built-in marker (``septfonds``, ``loan09``) or a marker TOML file.

    Raises:
        ConfigError: naming the file and key for an unreadable file, invalid TOML, a missing,
            unknown or mistyped key, or an invalid marker (``bar``, ``bar[2].x_left_m``, ...).
    """
    source, spec = config.load("marker", MarkerFile, name_or_path)
    return _marker_from_table(source, spec, "")


def marker_to_toml(marker: Marker) -> str:
    """The marker in the file format read by :func:`load_marker` (floats written exactly)."""
    return tomli_w.dumps(_marker_table(marker))


def _marker_table(marker: Marker) -> dict[str, Any]:
    return {
        "runway_width_m": float(marker.runway_width_m),
        "bar": [{k: float(getattr(b, k)) for k in ("x_left_m", "x_right_m", "z_near_m", "z_far_m")}
                for b in marker.bars],
    }


def _builtin_dir(kind: str) -> Path:
    return Path(str(resources.files("datasets") / "builtin" / kind))


def _runway_marker(source: str, spec: RunwayFile, base_dir: Path) -> Marker:
    ref = spec.runway.marker
    if ref is not None and spec.marker is not None:
        raise ConfigError(
            source, "runway.marker", "give either runway.marker or a [marker] table, not both"
        )
    if spec.marker is not None:
        return _marker_from_table(source, spec.marker, "marker")
    if ref is None:
        raise ConfigError(
            source, "runway.marker", "missing required key: a built-in marker name, "
            "'standard-icao', 'standard-faa', a marker file path, or a [marker] table",
        )
    if ref in STANDARD_MARKER_NAMES:
        try:
            return standard_marker(spec.runway.width_m, STANDARD_MARKER_NAMES[ref])
        except RunwayValueError as exc:
            raise ConfigError(source, "runway.marker", f"{ref!r}: {exc.reason}") from None
    if ref in config.builtin_names("marker"):
        return load_marker(ref)
    path = Path(ref).expanduser()
    if not path.is_absolute():
        path = base_dir / path
    if not path.is_file():
        known = ", ".join(config.builtin_names("marker")) or "none"
        raise ConfigError(
            source, "runway.marker", f"{ref!r} is not 'standard-icao', 'standard-faa', a built-in "
            f"marker ({known}), nor a file (looked for {path})",
        )
    try:
        return load_marker(path)
    except ConfigError as exc:
        raise ConfigError(
            exc.source, exc.key, f"{exc.reason} (marker of {source}, runway.marker)"
        ) from None


SITE_RUNWAY_NAME = "site"


def site_runway(lat_deg: float, lon_deg: float, height_m: float, heading_deg: float = 0.0) -> Runway:
    """A stand-in runway that only anchors the local frames N and R at a geodetic point.

    For logs and live links that name no runway (a multirotor flight, a test drive): the origin
    is the given WGS84 point (``height_m`` above the ellipsoid), R is rotated ``heading_deg`` from
    north, there is no ILS, and the marker is the ICAO standard one of a 30 m runway (nothing
    will ever see it). The name is :data:`SITE_RUNWAY_NAME` so consumers can tell it apart.

    Raises:
        RunwayValueError: a non-finite or out-of-range coordinate.
    """
    heading = float(heading_deg) % 360.0
    return Runway(
        name=SITE_RUNWAY_NAME, threshold_lat_deg=float(lat_deg), threshold_lon_deg=float(lon_deg),
        elevation_m=float(height_m), geoid_undulation_m=0.0, heading_deg=heading,
        length_m=1000.0, width_m=30.0, marker=standard_marker(30.0), marker_setback_m=0.0,
    )


def load_runway(name_or_path: str | Path) -> Runway:
    """Load a built-in runway (``septfonds``, ``loan09``) or a runway TOML file.

    The marker is ``runway.marker`` (a built-in marker name, ``"standard-icao"`` or
    ``"standard-faa"`` generated from the width, or a marker file path relative to the runway
    file) or an inline ``[marker]`` table; an ``[ils]`` table (even empty) adds an ILS.

    Raises:
        ConfigError: naming the file and key (``runway.heading_deg``, ``marker.bar[1].x_left_m``,
            ``ils.glide_path_deg``, ...) for any missing, unknown, mistyped or invalid value.
    """
    text = str(name_or_path)
    source, spec = config.load("runway", RunwayFile, name_or_path)
    builtin = text in config.builtin_names("runway")
    base_dir = _builtin_dir("runway") if builtin else Path(source).parent
    marker = _runway_marker(source, spec, base_dir)
    r = spec.runway
    try:
        runway = Runway(
            name=r.name, threshold_lat_deg=r.threshold_lat_deg,
            threshold_lon_deg=r.threshold_lon_deg, elevation_m=r.elevation_m,
            geoid_undulation_m=r.geoid_undulation_m, heading_deg=r.heading_deg,
            length_m=r.length_m, width_m=r.width_m, marker=marker,
            marker_setback_m=r.marker_setback_m, designation=r.designation,
        )
    except RunwayValueError as exc:
        key = f"runway.{exc.field}"
        if exc.field == "marker":
            key = "marker.runway_width_m" if spec.marker is not None else "runway.marker"
        raise ConfigError(source, key, exc.reason) from None
    if spec.ils is None:
        return runway
    try:
        ils = IlsGeometry(runway.threshold_z_m, runway.end_z_m, **spec.ils.model_dump())
    except RunwayValueError as exc:
        raise ConfigError(source, f"ils.{exc.field}", exc.reason) from None
    return replace(runway, ils=ils)


def runway_to_toml(runway: Runway) -> str:
    """The runway in the file format read by :func:`load_runway`: marker inline, floats exact."""
    table: dict[str, Any] = {"name": runway.name}
    table.update({k: float(getattr(runway, k)) for k in (
        "threshold_lat_deg", "threshold_lon_deg", "elevation_m", "geoid_undulation_m",
        "heading_deg", "length_m", "width_m", "marker_setback_m",
    )})
    table["designation"] = runway.designation
    doc: dict[str, Any] = {"runway": table, "marker": _marker_table(runway.marker)}
    if runway.ils is not None:
        doc["ils"] = {k: float(getattr(runway.ils, k)) for k in IlsGeometry.PARAMETERS}
    return tomli_w.dumps(doc)
