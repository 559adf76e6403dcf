"""Detector stage 1: edge points (seed 000, section 3.1).

Vertical edges come from a 3 x 3 Sobel x-derivative evaluated on every ``row_step``-th row of the
grayscale image; horizontal edges from the same operator on the transposed image (so both are
row scans, as on the seed's GPU). Along each scanned row, local extrema of the response whose
magnitude exceeds ``threshold`` are kept, separately for the two polarities:

========  =================================  ======================================
kind      image                               meaning for a bright bar
========  =================================  ======================================
LEFT      response > 0 in the row scan        dark-to-bright going right: left edge
RIGHT     response < 0 in the row scan        bright-to-dark going right: right edge
TOP       response > 0 in the column scan     dark-to-bright going down: top (far) edge
BOTTOM    response < 0 in the column scan     bright-to-dark going down: bottom (near) edge
========  =================================  ======================================

Each extremum gets a sub-pixel position along its scan line from a parabola through the three
responses around it. Singletons (extrema with no neighbour of the same kind in the adjacent
scan lines) are removed in stage 2, where the chains are built.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from vision.kernels import column_extrema, finish_extrema

__all__ = ["EdgeKind", "EdgeOptions", "EdgePoints", "sobel_scan", "scan_extrema", "row_scan",
           "column_scan", "detect_edges", "ScanRegion"]


class EdgeKind(enum.Enum):
    """Which side of a bright bar an edge point belongs to."""

    LEFT = "left"
    RIGHT = "right"
    TOP = "top"
    BOTTOM = "bottom"

    @property
    def vertical(self) -> bool:
        """True for LEFT/RIGHT (found by the row scan of the image itself)."""
        return self in (EdgeKind.LEFT, EdgeKind.RIGHT)


@dataclass(frozen=True)
class EdgeOptions:
    """Stage 1 parameters.

    Attributes:
        threshold: minimum |Sobel response| of an edge point, grey levels x 4 (the 3 x 3 Sobel of
            a sharp step of height ``c`` peaks at ``4 c``). Default 60: a 15 grey-level step
            (100 runs ~2x faster on grass texture but loses the steep side edges of the outer
            bars below ~150 m, where the row scan sees only the cosine of their gradient).
        row_step: scan every ``row_step``-th row (and column, on the transposed image); default 2
            as in the seed. 1 scans every row.
    """

    threshold: float = 60.0
    row_step: int = 2

    def __post_init__(self) -> None:
        if not self.threshold > 0.0:
            raise ValueError(f"EdgeOptions.threshold must be positive, got {self.threshold}")
        if int(self.row_step) != self.row_step or self.row_step < 1:
            raise ValueError(f"EdgeOptions.row_step must be a positive integer, "
                             f"got {self.row_step}")


@dataclass(frozen=True)
class EdgePoints:
    """Extrema of one kind, in scan coordinates.

    Attributes:
        kind: :class:`EdgeKind`.
        scan_shape: ``(n_scan_lines, line_length)`` of the scan grid.
        line: (n,) scan-line index (row index of the sub-sampled grid), int.
        pos: (n,) integer position along the scan line, px, int.
        pos_sub_px: (n,) sub-pixel position along the scan line, px.
        strength: (n,) |response| at the extremum.
        row_step: sampling step of the scan lines, px.
    """

    kind: EdgeKind
    scan_shape: tuple[int, int]
    line: np.ndarray
    pos: np.ndarray
    pos_sub_px: np.ndarray
    strength: np.ndarray
    row_step: int

    def __len__(self) -> int:
        return int(self.line.size)

    def line_coord_px(self) -> np.ndarray:
        """(n,) image coordinate of each point's scan line, px (the y of a row scan)."""
        return 1.0 + self.row_step * self.line.astype(np.float64)

    def xy_px(self) -> np.ndarray:
        """(n, 2) image coordinates ``(x, y)`` (distorted pixels, centres at integers)."""
        t = self.line_coord_px()
        if self.kind.vertical:
            return np.column_stack([self.pos_sub_px, t])
        return np.column_stack([t, self.pos_sub_px])


def sobel_scan(gray: np.ndarray, row_step: int) -> np.ndarray:
    """3 x 3 Sobel x-derivative of ``gray`` on rows ``1, 1 + row_step, ...``.

    Equal to ``cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3)[1:-1:row_step]`` (the first and last
    image rows, which need a border, are not scanned; the first and last column are 0, as
    OpenCV's reflected border gives there). It *is* that: one vectorised full-frame
    ``cv2.Sobel`` pass costs less than evaluating the operator on the scanned rows alone with
    strided array operations (0.35 ms against 1.3 ms at 2048 x 1536 on one core), so the rows
    in between are computed and never read; the scan itself (extrema, chains) sees only every
    ``row_step``-th row.

    Args:
        gray: (H, W) uint8.
        row_step: sampling step, rows.

    Returns:
        (n, W) int16 response, a strided view into the full-frame result.
    """
    return _sobel(gray, 1, 0)[1:-1:int(row_step)]


_COLUMN_MASKS: dict[tuple[int, int, int], np.ndarray] = {}


def _scan_columns(h: int, w: int, step: int) -> np.ndarray:
    """(h, w) uint8 mask, 255 on the scanned columns ``1, 1 + step, ...``, 0 elsewhere (cached per
    shape: ANDing the candidate mask with it halves the candidates of the column scan)."""
    key = (h, w, step)
    m = _COLUMN_MASKS.get(key)
    if m is None:
        if len(_COLUMN_MASKS) > 8:
            _COLUMN_MASKS.clear()
        m = np.zeros((h, w), np.uint8)
        m[:, 1:w - 1:step] = 255
        _COLUMN_MASKS[key] = m
    return m


_NO_LABELS = np.zeros((1, 1), np.int32)  # column_extrema's block labels of a scan without region


def _sobel(gray: np.ndarray, dx: int, dy: int) -> np.ndarray:
    return cv2.Sobel(gray, cv2.CV_16S, dx, dy, ksize=3)


def _subpixel(vl: np.ndarray, vc: np.ndarray, vr: np.ndarray) -> np.ndarray:
    """Offset of the vertex of the parabola through (-1, vl), (0, vc), (1, vr), in [-0.5, 0.5]
    (0 where the three values do not make a maximum)."""
    den = vl - 2.0 * vc + vr
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0.0, 0.5 * (vl - vr) / den, 0.0)
    return np.clip(off, -0.5, 0.5)


def _candidates(response: np.ndarray, threshold: float, mask: np.ndarray | None = None
                ) -> np.ndarray:
    """(n, 2) ``(x, y)`` of the pixels with ``|response| > threshold`` (and ``mask``, uint8),
    row-major order.

    Edges are sparse: comparing once and testing the extremum condition on the few pixels
    above the threshold is far cheaper than full-frame morphology per polarity. The response is
    integer, so ``|r| > threshold`` is ``|r| > floor(threshold)``, tested on the 8-bit saturated
    magnitude while the threshold is below 255 (other responses: two comparisons).
    """
    integer = np.issubdtype(response.dtype, np.integer)
    t = float(np.floor(threshold)) if integer else float(threshold)
    if integer and t < 255.0:
        m = cv2.compare(cv2.convertScaleAbs(response), t, cv2.CMP_GT)
    else:
        m = cv2.bitwise_or(cv2.compare(response, t, cv2.CMP_GT),
                           cv2.compare(response, -t, cv2.CMP_LT))
    if mask is not None:
        m = cv2.bitwise_and(m, mask)
    nz = cv2.findNonZero(m)
    if nz is None:
        return np.zeros((0, 2), np.intp)
    return nz.reshape(-1, 2).astype(np.intp)


def _extrema_along(vl: np.ndarray, vc: np.ndarray, vr: np.ndarray, positive: bool) -> np.ndarray:
    """Which candidates (response ``vc`` between ``vl`` and ``vr`` along the scan line) are local
    maxima (``positive``) or minima: not below (above) the left neighbour and strictly above
    (below) the right one, so a two-pixel plateau keeps its left point."""
    if positive:
        return (vc > 0) & (vc >= vl) & (vc > vr)
    return (vc < 0) & (vc <= vl) & (vc < vr)


def scan_extrema(response: np.ndarray, threshold: float, positive: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Local maxima (``positive``) or minima along each row of ``response`` beyond ``threshold``.

    A point is an extremum when it is the largest (smallest) of its 3-pixel row neighbourhood
    and strictly larger (smaller) than its right neighbour: a two-pixel plateau keeps its left
    point, whose parabola then puts the edge half-way between the two. The first and last
    column are never extrema.

    Returns:
        ``(line, pos, pos_sub_px, strength)`` as in :class:`EdgePoints`.
    """
    nz = _candidates(response, threshold)
    nz = nz[(nz[:, 0] > 0) & (nz[:, 0] < response.shape[1] - 1)]
    pos, line = nz[:, 0], nz[:, 1]
    return _finish(response[line, pos - 1], response[line, pos], response[line, pos + 1],
                   line, pos, positive)


def _finish(vl, vc, vr, line, pos, positive: bool):
    keep = _extrema_along(vl, vc, vr, positive)
    line, pos = line[keep], pos[keep]
    sign = 1.0 if positive else -1.0
    vl = sign * vl[keep].astype(np.float64)
    vc = sign * vc[keep].astype(np.float64)
    vr = sign * vr[keep].astype(np.float64)
    return line, pos, pos + _subpixel(vl, vc, vr), vc


def row_scan(gray: np.ndarray, options: EdgeOptions = EdgeOptions()
             ) -> dict[EdgeKind, EdgePoints]:
    """The LEFT and RIGHT edge points: extrema of the x-derivative on rows ``1, 1 + row_step,
    ...`` (scan line i = image row ``1 + row_step i``, position = column)."""
    step = int(options.row_step)
    w = gray.shape[1]
    resp = sobel_scan(gray, step)
    nz = _candidates(resp, float(options.threshold))
    nz = nz[(nz[:, 0] > 0) & (nz[:, 0] < w - 1)]
    pos, line = nz[:, 0], nz[:, 1]
    vals = resp[line, pos - 1], resp[line, pos], resp[line, pos + 1]
    line, pos = np.ascontiguousarray(line, np.int64), np.ascontiguousarray(pos, np.int64)
    # _finish (the numpy reference) in one compiled pass per polarity
    return {kind: EdgePoints(kind, resp.shape, *finish_extrema(line, pos, *vals, positive), step)
            for kind, positive in ((EdgeKind.LEFT, True), (EdgeKind.RIGHT, False))}


@dataclass(frozen=True)
class ScanRegion:
    """Part of an image, as a grid of square blocks.

    Attributes:
        block_px: block side, px.
        blocks: (ceil(H / block_px), ceil(W / block_px)) bool, True = in the region.
    """

    block_px: int
    blocks: np.ndarray

    def boxes(self, shape: tuple[int, int]) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
        """Block labels (grid, int32; 0 outside) of the 8-connected parts of the region and
        the pixel box ``(x0, y0, x1, y1)`` (exclusive ends, clipped to ``shape``) of each part
        (label ``i + 1``)."""
        n, lab, stats, _ = cv2.connectedComponentsWithStats(self.blocks.astype(np.uint8),
                                                            connectivity=8, ltype=cv2.CV_32S)
        h, w = shape
        b = self.block_px
        boxes = [(int(x * b), int(y * b), int(min(w, (x + bw) * b)), int(min(h, (y + bh) * b)))
                 for x, y, bw, bh in stats[1:n, :4]]
        return lab, boxes


def column_scan(gray: np.ndarray, options: EdgeOptions = EdgeOptions(),
                region: ScanRegion | None = None) -> dict[EdgeKind, EdgePoints]:
    """The TOP and BOTTOM edge points: the same operator on the transposed image, i.e. extrema
    of the y-derivative along columns ``1, 1 + row_step, ...`` (scan line i = image column
    ``1 + row_step i``, position = row).

    The scan runs in place (neighbours along a column are the rows above and below) instead of
    transposing the image, and its points come in the order of the transposed scan (by column,
    then row). ``region``, if given, limits the scan to a part of the image (the detector passes
    the areas where a clamp can be closed): the derivative is evaluated on the bounding box of
    each connected part only (grown by 2 px, so the values equal the full-frame ones) and the
    points outside the region are dropped.
    """
    step = int(options.row_step)
    thr = float(options.threshold)
    h, w = gray.shape
    n_cols = len(range(1, w - 1, step))
    if region is None:
        parts = [(0, 0, w, h, None)]
    else:
        expect = (-(-h // region.block_px), -(-w // region.block_px))
        if region.blocks.shape != expect:
            raise ValueError(f"region grid is {region.blocks.shape}, expected {expect} for a "
                             f"{w} x {h} image in {region.block_px} px blocks")
        lab, boxes = region.boxes((h, w))
        parts = [(x0, y0, x1, y1, i + 1) for i, (x0, y0, x1, y1) in enumerate(boxes)]
    cols, rows, vals = [], [], []
    for x0, y0, x1, y1, label in parts:
        # the box grown by 2 px: the derivative at the box's rows +-1 is then exact
        ex0, ey0, ex1, ey1 = max(0, x0 - 2), max(0, y0 - 2), min(w, x1 + 2), min(h, y1 + 2)
        roi = gray[ey0:ey1, ex0:ex1]
        if roi.shape[0] < 3 or roi.shape[1] < 3:
            continue
        gy = _sobel(roi, 0, 1)
        mask = None
        if step > 1:
            mask = _scan_columns(h, w, step)[ey0:ey1, ex0:ex1]
        nz = _candidates(gy, thr, mask)
        # the candidates' bounds, block labels and extremum test and the transposed scan's
        # order in one compiled pass (at close range the region is most of the frame, ~10^5
        # candidates: the numpy masks, gathers and argsort cost 8-11 ms at 2048 x 1536)
        col, row, v = column_extrema(
            gy, nz, ex0, ey0, max(1, x0), x1, max(1, y0), min(y1, h - 1), 1,
            1 + step * (n_cols - 1), step, lab if label is not None else _NO_LABELS,
            -1 if label is None else int(label), region.block_px if region is not None else 1)
        cols.append(col)
        rows.append(row)
        vals.append(v)
    if cols:
        col, row = np.concatenate(cols), np.concatenate(rows)
        v = np.concatenate(vals, axis=1)
    else:
        col = row = np.zeros(0, np.intp)
        v = np.zeros((3, 0), np.int16)
    line = np.ascontiguousarray((col - 1) // step, np.int64)
    row = np.ascontiguousarray(row, np.int64)
    out: dict[EdgeKind, EdgePoints] = {}
    for kind, positive in ((EdgeKind.TOP, True), (EdgeKind.BOTTOM, False)):
        # _finish (the numpy reference) in one compiled pass
        ln, ps, sub, strength = finish_extrema(line, row, np.ascontiguousarray(v[0]),
                                               np.ascontiguousarray(v[1]),
                                               np.ascontiguousarray(v[2]), positive)
        if len(cols) > 1:  # one part's points are in the transposed scan's order already
            order = np.argsort(ln * h + ps, kind="stable")
            ln, ps, sub, strength = ln[order], ps[order], sub[order], strength[order]
        out[kind] = EdgePoints(kind, (n_cols, h), ln, ps, sub, strength, step)
    return out


def detect_edges(gray: np.ndarray, options: EdgeOptions = EdgeOptions()
                 ) -> dict[EdgeKind, EdgePoints]:
    """Stage 1 on a (H, W) uint8 image: the edge points of the four kinds, over the whole
    image (:func:`row_scan` and :func:`column_scan`).

    Returns:
        ``{EdgeKind: EdgePoints}`` with all four kinds.
    """
    return {**row_scan(gray, options), **column_scan(gray, options)}
