"""Compiled inner loops of the detector (numba, ``cache=True``).

Only loops whose per-element work is a handful of operations on short, data-dependent windows
or small systems live here: in numpy they are dozens of small array operations per call, each
paying the interpreter's fixed cost (~5-20 us) on arrays of a few thousand elements, which is
where stages 2-6 spent their time (docs/vision.md, "Speed"):

* :func:`edge_points` -- stage 5 edge search (numpy reference :func:`vision.refine._edge_points`),
  and its :func:`side_table` (numpy reference :func:`vision.refine._side_table_reference`),
* :func:`box_sums`, :func:`bar_contrasts` -- stage 5 bar contrasts (numpy reference
  :func:`vision.refine._rect_contrast_reference`, ``cv2.integral`` image differences),
* :func:`column_extrema`, :func:`finish_extrema` -- stage 1's extremum tests, sub-pixel
  positions and the column scan's order (references: :func:`vision.edges._finish` and the
  transposed-image definition in ``tests/test_vision_fast_paths.py``),
* :func:`clamping`, :func:`nearest_pairs` -- stage 3 clamp test and side pairs (numpy
  references :func:`vision.quads._clamping`, :func:`vision.quads._side_pairs_reference`),
* :func:`side_line_samples`, :func:`side_line_fit` -- the side-line detector around the
  image sampling (numpy reference :func:`vision.sidelines._one_edge_reference`),
* :func:`fit_lines`, :func:`line_corners` -- stage 5 side lines and their intersections,
* :func:`homography_lsq` -- the homography of the corners (as ``cv2.findHomography(.., 0)``),
* :func:`pnp_gauss_newton` -- stage 6 planar PnP iterations,
* :func:`match_dp` -- stage 4 dynamic programme,
* :func:`sorted_components` -- stage 2 chain labels,
* :func:`branch_vote` -- stage 2 main-branch vote (numpy reference
  :func:`vision.chains._vote_reference`).

Each computes what the numpy (or OpenCV) formulation it replaced computed, with the same
formulas; ``tests/test_vision_fast_paths.py`` checks them against such references.

The first call of a kernel in a fresh cache compiles it (a few seconds); the machine code is
cached next to this file (``__pycache__``) and loaded in later processes.
"""
from __future__ import annotations

import numba
import numpy as np

__all__ = ["edge_points", "box_sums", "bar_contrasts", "column_extrema", "finish_extrema",
           "clamping", "nearest_pairs", "side_line_samples", "side_line_fit", "side_table",
           "fit_lines", "line_corners", "pnp_gauss_newton", "match_dp", "warm_up",
           "sorted_components", "homography_lsq", "branch_vote"]


@numba.njit(cache=True, nogil=True)
def edge_points(image: np.ndarray, valid: np.ndarray, H: np.ndarray,
                x0_m: float, z0_m: float, sx: float, sz: float,
                side_index: np.ndarray, across: np.ndarray, line_lo: np.ndarray,
                line_hi: np.ndarray, start: np.ndarray, n_pos: np.ndarray, moment: np.ndarray,
                sign: np.ndarray, top_px: np.ndarray, floor_frac: np.ndarray,
                min_strength: float):
    """Edge points of every side, one per top-view line crossing it (see
    :func:`vision.refine._edge_points`, the numpy reference of the same computation).

    Side ``s`` is searched on the top-view lines ``line_lo[s] .. line_hi[s]`` (rows of the
    top view ``image`` when ``across[s]``, i.e. a side running along ``z_R``; else its
    columns), positions ``start[s] .. start[s] + n_pos[s] - 1`` along the line, on the top
    view smoothed 1-2-1 across the line (along ``z_R`` for rows, ``x_R`` for columns; the
    border replicated), computed here for the samples searched only: bit for bit what
    ``cv2.sepFilter2D`` of the whole top view gives in float32 (``(a u + a d) + b c``, the
    order OpenCV sums in), without smoothing the rest of it. Per line:
    forward differences ``d`` (times ``sign[s]``), their largest value away from the window
    ends by ``moment[s]``, rejected below ``min_strength`` grey levels per image px
    (``d * top_px[s]``) or where a sample is not ``valid``; two mean-shift steps of the
    centroid window ``+-moment[s]``; then the centroid of the differences weighed by their
    excess over ``floor_frac[s]`` of the window's largest, taken at the undistorted image
    positions (through ``H``) of the midpoints between samples. Where the window reaches past
    the image (samples not ``valid``), the line is searched on the run of valid samples around
    the window's middle, if that still holds ``2 moment[s] + 4`` samples and more than half the
    window (the near edge of a marker at the bottom of the frame).

    Returns ``(uv (n, 2), side (n,))`` of the lines that gave a point.
    """
    n_sides = side_index.shape[0]
    total = 0
    for s in range(n_sides):
        total += max(line_hi[s] - line_lo[s] + 1, 0)
    uv = np.empty((total, 2))
    out_side = np.empty(total, np.int64)
    n_out = 0
    n_rows, n_cols = image.shape
    k1, k2 = np.float32(0.25), np.float32(0.5)
    for s in range(n_sides):
        npos = n_pos[s]
        D = npos - 1
        m = moment[s]
        sg = np.float32(sign[s])
        p0 = start[s]
        acr = across[s]
        d = np.empty(D, np.float32)
        mid = npos // 2
        run_min = max(2 * m + 4, npos // 2 + m + 2)
        for line in range(line_lo[s], line_hi[s] + 1):
            # the run of valid samples a .. b - 1 around the window's middle (one pass, as
            # the all-valid test it replaces: a window inside the image is the common case)
            a = 0
            b = npos
            if acr:
                for j in range(npos):
                    if not valid[line, p0 + j]:
                        if j < mid:
                            a = j + 1
                        else:
                            b = j
                            break
            else:
                for j in range(npos):
                    if not valid[p0 + j, line]:
                        if j < mid:
                            a = j + 1
                        else:
                            b = j
                            break
            if b - a < run_min or b <= mid:
                continue
            lo_d, hi_d = a, b - 1  # differences lo_d .. hi_d - 1
            if acr:
                up, dn = max(line - 1, 0), min(line + 1, n_rows - 1)
                prev = (k1 * image[up, p0 + a] + k1 * image[dn, p0 + a]) + k2 * image[line, p0 + a]
                for j in range(lo_d, hi_d):
                    col = p0 + j + 1
                    cur = (k1 * image[up, col] + k1 * image[dn, col]) + k2 * image[line, col]
                    d[j] = sg * (cur - prev)
                    prev = cur
            else:
                lf, rt = max(line - 1, 0), min(line + 1, n_cols - 1)
                prev = (k1 * image[p0 + a, lf] + k1 * image[p0 + a, rt]) + k2 * image[p0 + a, line]
                for j in range(lo_d, hi_d):
                    row = p0 + j + 1
                    cur = (k1 * image[row, lf] + k1 * image[row, rt]) + k2 * image[row, line]
                    d[j] = sg * (cur - prev)
                    prev = cur
            # strongest step away from the run's ends (first maximum, as numpy's argmax)
            k = lo_d + m
            best = d[k]
            for j in range(lo_d + m + 1, hi_d - m):
                if d[j] > best:
                    best = d[j]
                    k = j
            if not (np.float32(best * np.float32(top_px[s])) >= min_strength):
                continue
            if not (k > lo_d + m and k < hi_d - m - 1):
                continue
            for _ in range(2):  # mean shift: centre the window on the centroid
                sw = 0.0
                swi = 0.0
                for o in range(-m, m + 1):
                    i = min(max(k + o, lo_d), hi_d - 1)
                    w = float(max(d[i], np.float32(0.0)))
                    sw += w
                    swi += w * i
                if sw > 0:
                    c = swi / sw
                    k = int(min(max(np.rint(c), lo_d + m), hi_d - 1 - m))
            wmax = d[k - m]
            for o in range(-m + 1, m + 1):
                wmax = max(wmax, d[k + o])
            fl = np.float32(floor_frac[s]) * wmax
            sw = 0.0
            su = 0.0
            sv = 0.0
            for o in range(-m, m + 1):
                w = float(max(d[k + o] - fl, np.float32(0.0)))
                if w == 0:
                    continue
                t = p0 + k + o + 0.5  # top-view position of the difference
                if acr:
                    x = x0_m + t / sx
                    z = z0_m + line / sz
                else:
                    x = x0_m + line / sx
                    z = z0_m + t / sz
                q0 = H[0, 0] * x + H[0, 1] * z + H[0, 2]
                q1 = H[1, 0] * x + H[1, 1] * z + H[1, 2]
                q2 = H[2, 0] * x + H[2, 1] * z + H[2, 2]
                sw += w
                su += w * (q0 / q2)
                sv += w * (q1 / q2)
            if sw > 0:
                uv[n_out, 0] = su / sw
                uv[n_out, 1] = sv / sw
                out_side[n_out] = side_index[s]
                n_out += 1
    return uv[:n_out], out_side[:n_out]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def column_extrema(gy: np.ndarray, cand: np.ndarray, ex0: int, ey0: int, x_lo: int, x_hi: int,
                   y_lo: int, y_hi: int, col_first: int, col_last: int, step: int,
                   lab: np.ndarray, label: int, block: int):
    """Stage 1 column scan of one part of the image: ``(col, row, values (3, n))`` of the
    local extrema of either polarity among the candidates, by column then row (the transposed
    scan's order within the part).

    ``gy`` is the y-derivative of the part's grown box, whose pixel ``(0, 0)`` is the image's
    ``(ey0, ex0)``; ``cand`` (m, 2) the box's ``(x, y)`` above the threshold in row-major
    order (``cv2.findNonZero``: thresholding is faster in OpenCV's vector code than in any
    loop). Kept: image columns ``col_first, col_first + step, ... <= col_last`` within
    ``x_lo .. x_hi - 1``, rows ``y_lo .. y_hi - 1``, block ``lab[row // block, col // block]
    == label`` (when ``label >= 0``), and a local maximum of a positive response (``>=`` the
    one above, ``>`` the one below) or a minimum of a negative one. ``values`` are the
    responses above, at and below. This is the numpy path's mask, gather and ``argsort``
    (by column) in one pass and a counting sort: at close range the region is most of the
    frame and the candidates ~10^5."""
    m = cand.shape[0]
    n_c = max((col_last - col_first) // step + 1, 0)
    tmp_k = np.empty(m, np.int64)
    tmp_r = np.empty(m, np.int64)
    per_col = np.zeros(n_c + 1, np.int64)
    n = 0
    for i in range(m):
        c = cand[i, 0] + ex0
        r = cand[i, 1] + ey0
        if c < x_lo or c >= x_hi or c > col_last or c < col_first or r < y_lo or r >= y_hi:
            continue
        if (c - col_first) % step != 0:
            continue
        if label >= 0 and lab[r // block, c // block] != label:
            continue
        rr, cc = r - ey0, c - ex0
        vc = np.int64(gy[rr, cc])
        vl = np.int64(gy[rr - 1, cc])
        vr = np.int64(gy[rr + 1, cc])
        if (vc > 0 and vc >= vl and vc > vr) or (vc < 0 and vc <= vl and vc < vr):
            k = (c - col_first) // step
            tmp_k[n] = k
            tmp_r[n] = r
            per_col[k + 1] += 1
            n += 1
    for k in range(n_c):
        per_col[k + 1] += per_col[k]
    cols = np.empty(n, np.int64)
    rows = np.empty(n, np.int64)
    vals = np.empty((3, n), np.int16)
    for i in range(n):  # stable: rows stay in order within a column
        k = tmp_k[i]
        j = per_col[k]
        per_col[k] += 1
        c = col_first + k * step
        r = tmp_r[i]
        cols[j] = c
        rows[j] = r
        vals[0, j] = gy[r - ey0 - 1, c - ex0]
        vals[1, j] = gy[r - ey0, c - ex0]
        vals[2, j] = gy[r - ey0 + 1, c - ex0]
    return cols, rows, vals


@numba.njit(cache=True, nogil=True, error_model="numpy")
def finish_extrema(line: np.ndarray, pos: np.ndarray, vl: np.ndarray, vc: np.ndarray,
                   vr: np.ndarray, positive: bool):
    """Stage 1's extrema of one polarity among scan candidates: ``(line, pos, pos_sub_px,
    strength)`` of the candidates that are local maxima (``positive``; else minima) of the
    responses ``vl, vc, vr`` left of / at / right of them (``vc >= vl`` and ``vc > vr``), in
    their order; the sub-pixel position from the parabola through the three (sign-flipped for
    minima) responses, its offset clipped to +-0.5, and the (flipped) response as strength:
    :func:`vision.edges._finish`, its numpy reference, in one pass."""
    n = line.shape[0]
    sg = 1.0 if positive else -1.0
    out_l = np.empty(n, np.int64)
    out_p = np.empty(n, np.int64)
    out_s = np.empty(n)
    out_v = np.empty(n)
    k = 0
    for i in range(n):
        a, b, c = np.int64(vl[i]), np.int64(vc[i]), np.int64(vr[i])
        if positive:
            keep = b > 0 and b >= a and b > c
        else:
            keep = b < 0 and b <= a and b < c
        if not keep:
            continue
        fl, fc, fr = sg * float(a), sg * float(b), sg * float(c)
        den = fl - 2.0 * fc + fr
        off = 0.5 * (fl - fr) / den if den < 0.0 else 0.0
        off = min(max(off, -0.5), 0.5)
        out_l[k] = line[i]
        out_p[k] = pos[i]
        out_s[k] = pos[i] + off
        out_v[k] = fc
        k += 1
    return out_l[:k].copy(), out_p[:k].copy(), out_s[:k].copy(), out_v[:k].copy()


@numba.njit(cache=True, nogil=True, error_model="numpy")
def nearest_pairs(lp0: np.ndarray, lp1: np.ndarray, rp0: np.ndarray, rp1: np.ndarray, k: int,
                  min_width_px: float, max_width_px: float, min_overlap: float):
    """Stage 3 side pairs (numpy reference :func:`vision.quads._side_pairs_reference`):
    ``(li, ri)`` indices of each left segment ``lp0 lp1`` (top end first) with its up to ``k``
    nearest right segments ``rp0 rp1`` to its right, nearest first: the x of the right
    segment's line at the left segment's mid height ``min_width_px .. max_width_px`` right of
    the left segment's midpoint, and the two overlapping vertically by at least
    ``min_overlap`` of the shorter one (ties in distance by index)."""
    nl, nr = lp0.shape[0], rp0.shape[0]
    out_l = np.empty(nl * k, np.int64)
    out_r = np.empty(nl * k, np.int64)
    dxs = np.empty(nr)
    taken = np.zeros(nr, np.bool_)
    n = 0
    for a in range(nl):
        lmx = 0.5 * (lp0[a, 0] + lp1[a, 0])
        lmy = 0.5 * (lp0[a, 1] + lp1[a, 1])
        lt, lb = lp0[a, 1], lp1[a, 1]
        for b in range(nr):
            rt, rb = rp0[b, 1], rp1[b, 1]
            xr = rp0[b, 0] + (lmy - rt) * (rp1[b, 0] - rp0[b, 0]) / (rb - rt)
            dx = xr - lmx
            overlap = min(lb, rb) - max(lt, rt)
            shorter = min(lb - lt, rb - rt)
            if dx >= min_width_px and dx <= max_width_px and overlap >= min_overlap * shorter:
                dxs[b] = dx
            else:
                dxs[b] = np.inf
            taken[b] = False
        for _ in range(k):
            best = -1
            for b in range(nr):
                if not taken[b] and dxs[b] < np.inf and (best < 0 or dxs[b] < dxs[best]):
                    best = b
            if best < 0:
                break
            taken[best] = True
            out_l[n] = a
            out_r[n] = best
            n += 1
    return out_l[:n].copy(), out_r[:n].copy()


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _meet(a0x, a0y, a1x, a1y, b0x, b0y, b1x, b1y):
    """Intersection of the lines ``a0 a1`` and ``b0 b1`` (NaN when parallel), the formula of
    :func:`vision.quads.line_intersection`."""
    dax, day = a1x - a0x, a1y - a0y
    dbx, dby = b1x - b0x, b1y - b0y
    den = dax * dby - day * dbx
    if abs(den) < 1e-12:
        return np.nan, np.nan
    wx, wy = b0x - a0x, b0y - a0y
    s = (wx * dby - wy * dbx) / den
    return a0x + s * dax, a0y + s * day


@numba.njit(cache=True, nogil=True, error_model="numpy")
def clamping(h0: np.ndarray, h1: np.ndarray, l0: np.ndarray, l1: np.ndarray, r0: np.ndarray,
             r1: np.ndarray, tol: float, overhang: float) -> np.ndarray:
    """(P, H) whether horizontal segment ``h0[k] h1[k]`` clamps the side pair ``p`` (left
    segment ``l0 l1``, right ``r0 r1``): the stage-3 test of :func:`vision.quads._clamping`
    (its numpy reference), per pair and segment in one loop: the bounding boxes overlap
    (``tol`` around the segment, and vertically around the pair); the segment's line meets
    both side lines within the side segments' height range and within its own x range (each
    ``+-tol``); and the segment is at most ``1 + overhang`` times the clamp's width there
    (plus ``2 tol``) long."""
    P, Hn = l0.shape[0], h0.shape[0]
    ok = np.zeros((P, Hn), np.bool_)
    for p in range(P):
        px_lo = min(min(l0[p, 0], l1[p, 0]), min(r0[p, 0], r1[p, 0]))
        px_hi = max(max(l0[p, 0], l1[p, 0]), max(r0[p, 0], r1[p, 0]))
        py_lo = min(min(l0[p, 1], l1[p, 1]), min(r0[p, 1], r1[p, 1])) - tol
        py_hi = max(max(l0[p, 1], l1[p, 1]), max(r0[p, 1], r1[p, 1])) + tol
        ly_lo, ly_hi = min(l0[p, 1], l1[p, 1]) - tol, max(l0[p, 1], l1[p, 1]) + tol
        ry_lo, ry_hi = min(r0[p, 1], r1[p, 1]) - tol, max(r0[p, 1], r1[p, 1]) + tol
        for k in range(Hn):
            hx_lo = min(h0[k, 0], h1[k, 0]) - tol
            hx_hi = max(h0[k, 0], h1[k, 0]) + tol
            hy_lo = min(h0[k, 1], h1[k, 1]) - tol
            hy_hi = max(h0[k, 1], h1[k, 1]) + tol
            if not (hx_lo <= px_hi and hx_hi >= px_lo and hy_lo <= py_hi and hy_hi >= py_lo):
                continue
            xl, yl = _meet(l0[p, 0], l0[p, 1], l1[p, 0], l1[p, 1],
                           h0[k, 0], h0[k, 1], h1[k, 0], h1[k, 1])
            if not (yl >= ly_lo and yl <= ly_hi and xl >= hx_lo and xl <= hx_hi):
                continue
            xr, yr = _meet(r0[p, 0], r0[p, 1], r1[p, 0], r1[p, 1],
                           h0[k, 0], h0[k, 1], h1[k, 0], h1[k, 1])
            if not (yr >= ry_lo and yr <= ry_hi and xr >= hx_lo and xr <= hx_hi):
                continue
            ex, ey = xr - xl, yr - yl
            width = np.sqrt(ex * ex + ey * ey)
            gx, gy = h1[k, 0] - h0[k, 0], h1[k, 1] - h0[k, 1]
            if np.sqrt(gx * gx + gy * gy) <= (1.0 + overhang) * width + 2.0 * tol:
                ok[p, k] = True
    return ok


@numba.njit(cache=True, nogil=True, error_model="numpy")
def side_line_samples(H: np.ndarray, x_m: float, zs: np.ndarray, s: np.ndarray):
    """Side-line sampling grid (numpy reference: :func:`vision.sidelines._one_edge_reference`):
    ``(P (n, 2), d (n, 2), ok (n,), pts (n, S, 2))``: the images through ``H`` of
    ``(x_m, zs[i])`` on the predicted edge, the unit image direction of ``+X_R`` there (from
    the image of ``x_m + 0.1``), whether both are finite and the direction nonzero, and the
    sample points ``P + s[j] d`` across the edge (``d`` of a not-``ok`` place is left
    unnormalised)."""
    n = zs.shape[0]
    S = s.shape[0]
    P = np.empty((n, 2))
    d = np.empty((n, 2))
    ok = np.zeros(n, np.bool_)
    pts = np.empty((n, S, 2))
    for i in range(n):
        z = zs[i]
        q0 = x_m * H[0, 0] + z * H[0, 1] + H[0, 2]
        q1 = x_m * H[1, 0] + z * H[1, 1] + H[1, 2]
        q2 = x_m * H[2, 0] + z * H[2, 1] + H[2, 2]
        xp = x_m + 0.1
        r0 = xp * H[0, 0] + z * H[0, 1] + H[0, 2]
        r1 = xp * H[1, 0] + z * H[1, 1] + H[1, 2]
        r2 = xp * H[2, 0] + z * H[2, 1] + H[2, 2]
        pu, pv = q0 / q2 if q2 != 0.0 else np.nan, q1 / q2 if q2 != 0.0 else np.nan
        xu, xv = r0 / r2 if r2 != 0.0 else np.nan, r1 / r2 if r2 != 0.0 else np.nan
        du, dv = xu - pu, xv - pv
        nrm = np.sqrt(du * du + dv * dv)
        P[i, 0], P[i, 1] = pu, pv
        good = np.isfinite(pu) and np.isfinite(pv) and nrm > 1e-9
        if good:
            du, dv = du / nrm, dv / nrm
        d[i, 0], d[i, 1] = du, dv
        ok[i] = good
        for j in range(S):
            pts[i, j, 0] = pu + s[j] * du
            pts[i, j, 1] = pv + s[j] * dv
    return P, d, ok, pts


@numba.njit(cache=True, nogil=True, error_model="numpy")
def side_line_fit(prof: np.ndarray, s: np.ndarray, P: np.ndarray, d: np.ndarray, mode: int,
                  step: float, m: int, min_strength: float, min_points: int):
    """One runway edge from its sampled profiles (numpy reference:
    :func:`vision.sidelines._one_edge_reference`): ``(n_good, c (2,), u (2,), sigma, n_kept)``.

    ``prof`` (n, S): the image along each place's direction ``d`` at offsets ``s`` (S,), px
    from ``P``; its derivative along ``s`` (central differences, one-sided at the ends, as
    ``np.gradient`` with spacing ``step``) times ``mode`` (+1 / -1; 0: its magnitude); per
    place the first maximum away from the ends by ``m`` samples, rejected below
    ``min_strength``, the edge offset the centroid of the positive derivatives within ``+-m``
    of it; ``n_good`` such points. When at least ``min_points``: the total-least-squares line
    through them (centroid ``c``, unit direction ``u``, rms normal residual ``sigma``) with up
    to two 3-sigma (at least 0.3 px) rejection rounds, ``n_kept`` points left."""
    n, S = prof.shape
    g = np.empty(S, np.float32)
    one, two = np.float32(step), np.float32(2.0 * step)
    q = np.empty((n, 2))
    nq = 0
    for i in range(n):
        g[0] = (prof[i, 1] - prof[i, 0]) / one
        for j in range(1, S - 1):
            g[j] = (prof[i, j + 1] - prof[i, j - 1]) / two
        g[S - 1] = (prof[i, S - 1] - prof[i, S - 2]) / one
        for j in range(S):
            if mode == 0:
                g[j] = abs(g[j])
            elif mode < 0:
                g[j] = -g[j]
        k = m
        best = g[m]
        for j in range(m + 1, S - m):
            if g[j] > best:
                best = g[j]
                k = j
        if not (best >= min_strength and k > m and k < S - m - 1):
            continue
        sw = 0.0
        sws = 0.0
        for o in range(-m, m + 1):
            w = float(max(g[k + o], np.float32(0.0)))
            sw += w
            sws += w * s[k + o]
        off = sws / sw if sw > 0.0 else np.nan
        if not np.isfinite(off):
            continue
        q[nq, 0] = P[i, 0] + off * d[i, 0]
        q[nq, 1] = P[i, 1] + off * d[i, 1]
        nq += 1
    c = np.full(2, np.nan)
    u = np.full(2, np.nan)
    if nq < min_points:
        return nq, c, u, np.nan, 0
    q = q[:nq].copy()
    sigma = np.nan
    for _ in range(3):
        nk = q.shape[0]
        cx = 0.0
        cy = 0.0
        for i in range(nk):
            cx += q[i, 0]
            cy += q[i, 1]
        cx /= nk
        cy /= nk
        sxx = 0.0
        syy = 0.0
        sxy = 0.0
        for i in range(nk):
            ex, ey = q[i, 0] - cx, q[i, 1] - cy
            sxx += ex * ex
            syy += ey * ey
            sxy += ex * ey
        # principal axis of the 2 x 2 scatter matrix (closed form)
        ang = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
        ux, uy = np.cos(ang), np.sin(ang)
        res = np.empty(nk)
        ss = 0.0
        for i in range(nk):
            res[i] = (q[i, 0] - cx) * -uy + (q[i, 1] - cy) * ux
            ss += res[i] * res[i]
        sigma = np.sqrt(ss / nk)
        lim = max(3.0 * sigma, 0.3)
        n_keep = 0
        for i in range(nk):
            if abs(res[i]) <= lim:
                n_keep += 1
        c[0], c[1], u[0], u[1] = cx, cy, ux, uy
        if n_keep == nk or n_keep < min_points:
            break
        kept = np.empty((n_keep, 2))
        j = 0
        for i in range(nk):
            if abs(res[i]) <= lim:
                kept[j, 0], kept[j, 1] = q[i, 0], q[i, 1]
                j += 1
        q = kept
    return nq, c, u, sigma, q.shape[0]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def box_sums(image: np.ndarray, valid: np.ndarray, all_valid: bool, i0: np.ndarray,
             i1: np.ndarray, j0: np.ndarray, j1: np.ndarray):
    """``(sums (n,), counts (n,))`` of the ``valid`` pixels of ``image`` in the boxes rows
    ``i0[k] .. i1[k]``, columns ``j0[k] .. j1[k]`` (inclusive, inside the image; empty when
    ``i1 < i0`` or ``j1 < j0``); ``all_valid`` skips the mask. Float64 sums, row by row: what
    the differences of ``cv2.integral`` images give (the stage-5 bar contrasts,
    :func:`vision.refine._rect_contrast`) without integrating the whole top view, whose boxes
    cover a fraction of it."""
    n = i0.shape[0]
    sums = np.zeros(n)
    counts = np.zeros(n)
    for k in range(n):
        acc = 0.0
        cnt = 0
        for i in range(i0[k], i1[k] + 1):
            for j in range(j0[k], j1[k] + 1):
                if all_valid or valid[i, j]:
                    acc += image[i, j]
                    cnt += 1
        sums[k] = acc
        counts[k] = cnt
    return sums, counts


@numba.njit(cache=True, nogil=True)
def _so3_exp(w: np.ndarray) -> np.ndarray:
    """``Exp(w)`` (Rodrigues, series near zero), as :func:`datasets.frames.so3_exp`."""
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    Km = np.zeros((3, 3))
    Km[0, 1], Km[0, 2] = -w[2], w[1]
    Km[1, 0], Km[1, 2] = w[2], -w[0]
    Km[2, 0], Km[2, 1] = -w[1], w[0]
    KK = Km @ Km
    if th2 < 1e-12:
        a, b = 1.0, 0.5
    else:
        th = np.sqrt(th2)
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th2
    out = np.eye(3) + a * Km + b * KK
    return out


@numba.njit(cache=True, nogil=True)
def _normal_equations(K: np.ndarray, R: np.ndarray, p: np.ndarray, P: np.ndarray,
                      uv: np.ndarray, W: np.ndarray):
    """``(info (6, 6), g (6,), sum of squared residuals, min depth)`` of the weighted planar
    PnP at ``(R, p)``: residuals ``uv - project(P)``, Jacobian in the Pose3 tangent (as
    :func:`vision.pose.pose_point_jacobian`)."""
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    info = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.zeros((2, 6))
    ss = 0.0
    zmin = np.inf
    for i in range(P.shape[0]):
        dx, dy, dz = P[i, 0] - p[0], P[i, 1] - p[1], P[i, 2] - p[2]
        X = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        Y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        Z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        zmin = min(zmin, Z)
        u0 = K[0, 0] * X + K[0, 1] * Y + K[0, 2] * Z
        u1 = K[1, 0] * X + K[1, 1] * Y + K[1, 2] * Z
        u2 = K[2, 0] * X + K[2, 1] * Y + K[2, 2] * Z
        r0, r1 = uv[i, 0] - u0 / u2, uv[i, 1] - u1 / u2
        ss += r0 * r0 + r1 * r1
        a00, a01, a02 = fx / Z, s / Z, -(fx * X + s * Y) / (Z * Z)
        a11, a12 = fy / Z, -fy * Y / (Z * Z)
        # J_uv_pC (2 x 3) @ J_pC (3 x 6), J_pC = [[p_C]x, -I]
        J[0, 0] = a01 * Z - a02 * Y
        J[0, 1] = -a00 * Z + a02 * X
        J[0, 2] = a00 * Y - a01 * X
        J[0, 3], J[0, 4], J[0, 5] = -a00, -a01, -a02
        J[1, 0] = a11 * Z - a12 * Y
        J[1, 1] = a12 * X
        J[1, 2] = -a11 * X
        J[1, 3], J[1, 4], J[1, 5] = 0.0, -a11, -a12
        w00, w01, w10, w11 = W[i, 0, 0], W[i, 0, 1], W[i, 1, 0], W[i, 1, 1]
        for c in range(6):
            wj0 = w00 * J[0, c] + w01 * J[1, c]
            wj1 = w10 * J[0, c] + w11 * J[1, c]
            g[c] += wj0 * r0 + wj1 * r1
            for a in range(6):
                info[a, c] += J[0, a] * wj0 + J[1, a] * wj1
    return info, g, ss, zmin


@numba.njit(cache=True, nogil=True)
def pnp_gauss_newton(K: np.ndarray, R0: np.ndarray, p0: np.ndarray, P: np.ndarray,
                     uv: np.ndarray, W: np.ndarray, max_iterations: int, tol: float):
    """Weighted Gauss-Newton planar PnP (the loop of :func:`vision.pose.refine_pose`).

    Returns ``(R, p, iterations, info, sum of squared residuals, status)`` with ``info`` and
    the residuals at the returned pose; ``status`` 1: a point went behind the camera (the pose
    is then meaningless). ``numpy.linalg.LinAlgError`` for a singular normal matrix.
    """
    R = R0.copy()
    p = p0.copy()
    it = 0
    for it in range(1, max_iterations + 1):
        info, g, ss, zmin = _normal_equations(K, R, p, P, uv, W)
        if zmin <= 1e-6:
            return R, p, it, info, ss, 1
        d = np.linalg.solve(info, g)
        R = R @ _so3_exp(d[:3])
        p = p + R @ d[3:]
        if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + d[3] * d[3] + d[4] * d[4] + d[5] * d[5] \
                < tol * tol:
            break
    info, g, ss, zmin = _normal_equations(K, R, p, P, uv, W)
    return R, p, it, info, ss, 0


@numba.njit(cache=True, nogil=True)
def _line_pass(pts, side, keep, n_sides):
    """Weighted (``keep``) TLS line per side: sums in point order, as ``np.bincount``."""
    n = np.zeros(n_sides)
    sx = np.zeros(n_sides)
    sy = np.zeros(n_sides)
    for i in range(pts.shape[0]):
        if keep[i]:
            s = side[i]
            n[s] += 1.0
            sx[s] += pts[i, 0]
            sy[s] += pts[i, 1]
    c = np.empty((n_sides, 2))
    for s in range(n_sides):
        nn = max(n[s], 1.0)
        c[s, 0], c[s, 1] = sx[s] / nn, sy[s] / nn
    sxx = np.zeros(n_sides)
    syy = np.zeros(n_sides)
    sxy = np.zeros(n_sides)
    for i in range(pts.shape[0]):
        if keep[i]:
            s = side[i]
            q0, q1 = pts[i, 0] - c[s, 0], pts[i, 1] - c[s, 1]
            sxx[s] += q0 * q0
            syy[s] += q1 * q1
            sxy[s] += q0 * q1
    d = np.empty((n_sides, 2))
    nrm = np.empty((n_sides, 2))
    for s in range(n_sides):
        ang = 0.5 * np.arctan2(2.0 * sxy[s], sxx[s] - syy[s])
        d[s, 0], d[s, 1] = np.cos(ang), np.sin(ang)
        nrm[s, 0], nrm[s, 1] = -d[s, 1], d[s, 0]
    res = np.empty(pts.shape[0])
    ss = np.zeros(n_sides)
    for i in range(pts.shape[0]):
        s = side[i]
        res[i] = (pts[i, 0] - c[s, 0]) * nrm[s, 0] + (pts[i, 1] - c[s, 1]) * nrm[s, 1]
        if keep[i]:
            ss[s] += res[i] * res[i]
    sigma = np.empty(n_sides)
    for s in range(n_sides):
        sigma[s] = np.sqrt(ss[s] / max(n[s], 1.0)) if n[s] > 2 else 0.0
    return n, c, d, nrm, res, sigma


@numba.njit(cache=True, nogil=True)
def fit_lines(pts: np.ndarray, side: np.ndarray, n_sides: int, min_points: int):
    """The line fits of :func:`vision.refine._fit_lines` (TLS per side, one 3-sigma rejection
    round), as loops: ``(centroid, direction, normal, sigma, n, S)``."""
    cnt = np.zeros(n_sides)
    for i in range(side.shape[0]):
        cnt[side[i]] += 1.0
    keep = np.ones(pts.shape[0], np.bool_)
    n, c, d, nrm, res, sigma = _line_pass(pts, side, keep, n_sides)
    new = np.empty(pts.shape[0], np.bool_)
    n_new = np.zeros(n_sides)
    for i in range(pts.shape[0]):
        new[i] = keep[i] and abs(res[i]) <= max(3.0 * sigma[side[i]], 0.3)
        if new[i]:
            n_new[side[i]] += 1.0
    redo = np.zeros(n_sides, np.bool_)
    any_redo = False
    for s in range(n_sides):
        redo[s] = n_new[s] < n[s] and n_new[s] >= 3
        any_redo = any_redo or redo[s]
    if any_redo:
        for i in range(pts.shape[0]):
            if redo[side[i]]:
                keep[i] = new[i]
        n, c, d, nrm, res, sigma = _line_pass(pts, side, keep, n_sides)
    S = np.zeros(n_sides)
    for i in range(pts.shape[0]):
        if keep[i]:
            s = side[i]
            a = (pts[i, 0] - c[s, 0]) * d[s, 0] + (pts[i, 1] - c[s, 1]) * d[s, 1]
            S[s] += a * a
    for s in range(n_sides):
        if cnt[s] < min_points:
            n[s] = 0.0
    return c, d, nrm, sigma, n, S


@numba.njit(cache=True, nogil=True)
def _find(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@numba.njit(cache=True, nogil=True)
def sorted_components(ks: np.ndarray, stride: int, link_px: int):
    """Connected components of scan points given by their sorted keys ``line * stride + pos``
    (the graph of :func:`vision.chains._components`: the next point on the same line at most
    ``link_px`` further, every point of the next line within ``+-link_px``), by union-find.

    Returns ``(n_components, labels (n,))``, labels 0.. numbered by each component's first
    point in key order (scan order).
    """
    n = ks.shape[0]
    parent = np.arange(n)
    lo = 0
    hi = 0
    for i in range(n):
        if i + 1 < n and ks[i + 1] - ks[i] <= link_px:
            a, b = _find(parent, i), _find(parent, i + 1)
            if a != b:
                parent[max(a, b)] = min(a, b)
        t_lo = ks[i] + stride - link_px
        t_hi = ks[i] + stride + link_px
        while lo < n and ks[lo] < t_lo:
            lo += 1
        if hi < lo:
            hi = lo
        while hi < n and ks[hi] <= t_hi:
            hi += 1
        for j in range(lo, hi):
            a, b = _find(parent, i), _find(parent, j)
            if a != b:
                parent[max(a, b)] = min(a, b)
    lab = np.full(n, -1, np.int64)
    root_lab = np.full(n, -1, np.int64)
    n_comp = 0
    for i in range(n):
        r = _find(parent, i)
        if root_lab[r] < 0:
            root_lab[r] = n_comp
            n_comp += 1
        lab[i] = root_lab[r]
    return n_comp, lab


@numba.njit(cache=True, nogil=True)
def branch_vote(t: np.ndarray, x: np.ndarray, order: np.ndarray, starts: np.ndarray,
                n_c: np.ndarray, samp: np.ndarray, ks: np.ndarray, prune_px: float,
                w: np.ndarray) -> None:
    """The line vote of :func:`vision.chains._main_branch`, in place on ``w`` (numpy reference
    :func:`vision.chains._vote_reference`, the same formulas): chain ``c`` is the points
    ``order[starts[c]:starts[c] + n_c[c]]``; each pair ``a < b`` of its first ``ks[c]`` samples
    ``samp[c]`` (in ``np.triu_indices`` order) is a line hypothesis, the first with the most
    points within ``prune_px`` wins, and ``w`` of the chain's points is 1 on it, 0 off it (left
    as it was when no pair spans a line)."""
    k = samp.shape[1]
    for c in range(starts.shape[0]):
        s0 = starts[c]
        n = n_c[c]
        best = -1
        bt0 = 0.0
        bx0 = 0.0
        bnt = 0.0
        bnx = 0.0
        for a in range(k):
            for b in range(a + 1, k):
                if a >= ks[c] or b >= ks[c]:
                    continue
                p0 = order[s0 + samp[c, a]]
                p1 = order[s0 + samp[c, b]]
                dt = t[p1] - t[p0]
                dx = x[p1] - x[p0]
                nrm = np.hypot(dt, dx)
                if not nrm > 0:
                    continue
                nt = -dx / nrm
                nx = dt / nrm
                t0 = t[p0]
                x0 = x[p0]
                votes = 0
                for i in range(n):
                    m = order[s0 + i]
                    if abs((t[m] - t0) * nt + (x[m] - x0) * nx) <= prune_px:
                        votes += 1
                if votes > best:
                    best = votes
                    bt0, bx0, bnt, bnx = t0, x0, nt, nx
        if best < 0:
            continue
        for i in range(n):
            m = order[s0 + i]
            w[m] = 1.0 if abs((t[m] - bt0) * bnt + (x[m] - bx0) * bnx) <= prune_px else 0.0


@numba.njit(cache=True, nogil=True)
def match_dp(C: np.ndarray, back: np.ndarray, unary: np.ndarray, base: np.ndarray,
             later: np.ndarray, delta: np.ndarray, wm: np.ndarray, u: np.ndarray,
             ratios: np.ndarray, missing_penalty: float, w_ratio: float,
             max_missing: int) -> None:
    """The dynamic programme of :func:`vision.matching.match_marker`, in place.

    ``C[b, j, k]``: least cost of a route that puts candidate ``j`` on pattern position ``b``
    with ``k`` candidates matched; ``back[b, j, k]`` = (previous position, previous candidate).
    A transition ``a -> b`` (``b - a - 1`` bars missing in between) from candidate ``i`` to a
    later candidate ``j`` costs ``base[i, j] + w_ratio * r`` with ``r`` the squared distance of
    ``j``'s near-edge midpoint from where ``ratios[a, b]`` widths along ``i``'s near edge put
    it, relative to that distance; the first ``i`` of least cost wins (numpy's argmin).
    """
    B, m, K = C.shape
    INF = np.inf
    for b in range(B):
        if b <= max_missing:
            for j in range(m):
                C[b, j, 1] = unary[j] + missing_penalty * b
        for a in range(max(0, b - 1 - max_missing), b):
            skip = missing_penalty * (b - a - 1)
            pair = np.empty((m, m))
            for i in range(m):
                for j in range(m):
                    if later[i, j]:
                        D = ratios[a, b] * wm[i, j]
                        e0 = delta[i, j, 0] - D * u[i, 0]
                        e1 = delta[i, j, 1] - D * u[i, 1]
                        dd = max(D, 1e-9)
                        pair[i, j] = base[i, j] + w_ratio * ((e0 * e0 + e1 * e1) / (dd * dd))
                    else:
                        pair[i, j] = INF
            for j in range(m):
                for k in range(1, K):
                    best = C[a, 0, k - 1] + pair[0, j]
                    bi = 0
                    for i in range(1, m):
                        c = C[a, i, k - 1] + pair[i, j]
                        if c < best:
                            best = c
                            bi = i
                    new = best + skip + unary[j]
                    if new < C[b, j, k]:
                        C[b, j, k] = new
                        back[b, j, k, 0] = a
                        back[b, j, k, 1] = bi


@numba.njit(cache=True, nogil=True)
def line_corners(c: np.ndarray, d: np.ndarray, nrm: np.ndarray, sigma: np.ndarray,
                 n: np.ndarray, S: np.ndarray, la: np.ndarray, lb: np.ndarray, floor: float):
    """Intersections (m, 2) of lines ``la[i]`` and ``lb[i]`` and their covariances (m, 2, 2),
    the formulas of :func:`vision.refine._corners`; NaN for (nearly) parallel lines."""
    m = la.shape[0]
    x = np.empty((m, 2))
    cov = np.empty((m, 2, 2))
    for i in range(m):
        a, b = la[i], lb[i]
        n00, n01, n10, n11 = nrm[a, 0], nrm[a, 1], nrm[b, 0], nrm[b, 1]
        det = n00 * n11 - n01 * n10
        if abs(det) < 1e-6:
            x[i, 0] = x[i, 1] = np.nan
            cov[i, 0, 0] = cov[i, 0, 1] = cov[i, 1, 0] = cov[i, 1, 1] = np.nan
            continue
        i00, i01, i10, i11 = n11 / det, -n01 / det, -n10 / det, n00 / det
        r0 = nrm[a, 0] * c[a, 0] + nrm[a, 1] * c[a, 1]
        r1 = nrm[b, 0] * c[b, 0] + nrm[b, 1] * c[b, 1]
        x0 = i00 * r0 + i01 * r1
        x1 = i10 * r0 + i11 * r1
        x[i, 0], x[i, 1] = x0, x1
        v = np.empty(2)
        for q in range(2):
            li = a if q == 0 else b
            k = max(n[li], 1.0)
            sig2 = max(sigma[li], floor) ** 2 * k / max(k - 2.0, 1.0)  # 2 line parameters
            t = (x0 - c[li, 0]) * d[li, 0] + (x1 - c[li, 1]) * d[li, 1]
            v[q] = sig2 * (1.0 / k + t * t / max(S[li], 1e-12))
        cov[i, 0, 0] = i00 * i00 * v[0] + i01 * i01 * v[1]
        cov[i, 0, 1] = i00 * i10 * v[0] + i01 * i11 * v[1]
        cov[i, 1, 0] = cov[i, 0, 1]
        cov[i, 1, 1] = i10 * i10 * v[0] + i11 * i11 * v[1]
    return x, cov


@numba.njit(cache=True, nogil=True)
def homography_lsq(src: np.ndarray, dst: np.ndarray, max_iterations: int):
    """``H`` (3, 3), ``H[2, 2] = 1``, mapping ``src`` (n, 2) to ``dst`` (n, 2), n >= 4: the
    normalised DLT, then Gauss-Newton on the reprojection error in ``dst`` (what
    ``cv2.findHomography(src, dst, 0)`` computes: DLT and Levenberg-Marquardt refinement).
    ``ok`` is False for a degenerate configuration."""
    n = src.shape[0]
    Ts = np.eye(3)
    Td = np.eye(3)
    for T, P in ((Ts, src), (Td, dst)):
        cx, cy = 0.0, 0.0
        for i in range(n):
            cx += P[i, 0]
            cy += P[i, 1]
        cx /= n
        cy /= n
        r = 0.0
        for i in range(n):
            r += np.sqrt((P[i, 0] - cx) ** 2 + (P[i, 1] - cy) ** 2)
        r /= n
        if r < 1e-12:
            return np.eye(3), False
        sc = np.sqrt(2.0) / r
        T[0, 0], T[1, 1], T[0, 2], T[1, 2] = sc, sc, -sc * cx, -sc * cy
    A = np.zeros((2 * n, 9))
    for i in range(n):
        x = Ts[0, 0] * src[i, 0] + Ts[0, 2]
        y = Ts[1, 1] * src[i, 1] + Ts[1, 2]
        u = Td[0, 0] * dst[i, 0] + Td[0, 2]
        v = Td[1, 1] * dst[i, 1] + Td[1, 2]
        A[2 * i, 0], A[2 * i, 1], A[2 * i, 2] = -x, -y, -1.0
        A[2 * i, 6], A[2 * i, 7], A[2 * i, 8] = u * x, u * y, u
        A[2 * i + 1, 3], A[2 * i + 1, 4], A[2 * i + 1, 5] = -x, -y, -1.0
        A[2 * i + 1, 6], A[2 * i + 1, 7], A[2 * i + 1, 8] = v * x, v * y, v
    _, _, Vt = np.linalg.svd(A.T @ A)
    Hn = np.ascontiguousarray(Vt[8]).reshape(3, 3)
    H = np.linalg.inv(Td) @ Hn @ Ts
    if abs(H[2, 2]) < 1e-15:
        return H, False
    H = H / H[2, 2]
    # Gauss-Newton on the 8 free entries (H[2, 2] = 1), reprojection error in dst
    J = np.zeros((2 * n, 8))
    res = np.zeros(2 * n)
    for _ in range(max_iterations):
        for i in range(n):
            x, y = src[i, 0], src[i, 1]
            w = H[2, 0] * x + H[2, 1] * y + 1.0
            if abs(w) < 1e-15:
                return H, False
            pu = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w
            pv = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w
            res[2 * i] = dst[i, 0] - pu
            res[2 * i + 1] = dst[i, 1] - pv
            J[2 * i, 0], J[2 * i, 1], J[2 * i, 2] = x / w, y / w, 1.0 / w
            J[2 * i, 6], J[2 * i, 7] = -pu * x / w, -pu * y / w
            J[2 * i + 1, 3], J[2 * i + 1, 4], J[2 * i + 1, 5] = x / w, y / w, 1.0 / w
            J[2 * i + 1, 6], J[2 * i + 1, 7] = -pv * x / w, -pv * y / w
        JtJ = J.T @ J
        step = np.linalg.solve(JtJ, J.T @ res)
        for k in range(8):
            H[k // 3, k % 3] += step[k]
        s2 = 0.0
        sh = 0.0
        for k in range(8):
            s2 += step[k] * step[k]
            sh += H[k // 3, k % 3] ** 2
        if s2 <= 1e-30 * max(sh, 1.0):
            break
    return H, True


@numba.njit(cache=True, nogil=True, error_model="numpy")
def bar_contrasts(image: np.ndarray, valid: np.ndarray, all_valid: bool, x0_m: float,
                  z0_m: float, sx: float, sz: float, xl: np.ndarray, xr: np.ndarray,
                  zn: np.ndarray, zf: np.ndarray) -> np.ndarray:
    """(n,) stage-5 contrast of the rectangles ``[xl, xr] x [zn, zf]`` (m in R) on a top view
    (pixel ``(i, j)`` at ``(x0_m + j / sx, z0_m + i / sz)``): the mean of the valid pixels in
    the rectangle's middle minus the largest mean of the strips just outside its four sides,
    ``-inf`` where the middle or every strip holds no valid pixel. The boxes, sums
    (:func:`box_sums`) and means of :func:`vision.refine._rect_contrast_reference` (its numpy
    formulation, with integral images), same formulas, in one call."""
    hh, ww = image.shape
    n = xl.shape[0]
    i0 = np.empty(5 * n, np.int64)
    i1 = np.empty(5 * n, np.int64)
    j0 = np.empty(5 * n, np.int64)
    j1 = np.empty(5 * n, np.int64)
    empty = np.zeros(5 * n, np.bool_)
    for b in range(n):
        W, L = xr[b] - xl[b], zf[b] - zn[b]
        # inside, left, right, near and far strips
        bx0 = (xl[b] + 0.25 * W, xl[b] - 0.35 * W, xr[b] + 0.1 * W, xl[b] + 0.2 * W,
               xl[b] + 0.2 * W)
        bx1 = (xr[b] - 0.25 * W, xl[b] - 0.1 * W, xr[b] + 0.35 * W, xr[b] - 0.2 * W,
               xr[b] - 0.2 * W)
        bz0 = (zn[b] + 0.25 * L, zn[b] + 0.2 * L, zn[b] + 0.2 * L, zn[b] - 0.2 * L,
               zf[b] + 0.05 * L)
        bz1 = (zf[b] - 0.25 * L, zf[b] - 0.2 * L, zf[b] - 0.2 * L, zn[b] - 0.05 * L,
               zf[b] + 0.2 * L)
        for r in range(5):
            k = 5 * b + r
            a0 = int(min(max(np.ceil((bx0[r] - x0_m) * sx), 0.0), float(ww)))
            a1 = int(min(max(np.floor((bx1[r] - x0_m) * sx), -1.0), float(ww - 1)))
            c0 = int(min(max(np.ceil((bz0[r] - z0_m) * sz), 0.0), float(hh)))
            c1 = int(min(max(np.floor((bz1[r] - z0_m) * sz), -1.0), float(hh - 1)))
            empty[k] = a1 < a0 or c1 < c0
            j0[k], j1[k] = a0, max(a1, a0 - 1)
            i0[k], i1[k] = c0, max(c1, c0 - 1)
    sums, counts = box_sums(image, valid, all_valid, i0, i1, j0, j1)
    out = np.empty(n)
    for b in range(n):
        mean = np.empty(5)
        cnt = np.empty(5)
        for r in range(5):
            k = 5 * b + r
            cnt[r] = 0.0 if empty[k] else counts[k]
            mean[r] = sums[k] / max(cnt[r], 1.0)
        outside = -np.inf
        for r in range(1, 5):
            if cnt[r] > 0:
                outside = max(outside, mean[r])
        if cnt[0] > 0 and np.isfinite(outside):
            out[b] = mean[0] - outside
        else:
            out[b] = -np.inf
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def side_table(xl: np.ndarray, xr: np.ndarray, zn: np.ndarray, zf: np.ndarray, x0_m: float,
               z0_m: float, sx: float, sz: float, n_rows: int, n_cols: int, px_x: float,
               px_z: float, corner_frac: float, search_frac: float, search_frac_z: float,
               moment_px: float):
    """The stage-5 side table of :func:`vision.refine._side_table_reference` (its numpy
    formulation, same formulas) in one call: ``(side_index, across, line_lo, line_hi, start,
    n_pos, moment, sign)`` of the sides (bar * 4 + 0 left, 1 right, 2 near, 3 far) whose lines
    and window fit in the top view."""
    B = xl.shape[0]
    index = np.empty(4 * B, np.int64)
    across = np.empty(4 * B, np.bool_)
    lo_out = np.empty(4 * B, np.int64)
    hi_out = np.empty(4 * B, np.int64)
    start = np.empty(4 * B, np.int64)
    n_pos = np.empty(4 * B, np.int64)
    moment = np.empty(4 * B, np.int64)
    sign = np.empty(4 * B)
    n = 0
    for b in range(B):
        L, W = zf[b] - zn[b], xr[b] - xl[b]
        r_lo = max(np.ceil((zn[b] + corner_frac * L - z0_m) * sz), 0.0)
        r_hi = min(np.floor((zf[b] - corner_frac * L - z0_m) * sz), float(n_rows - 1))
        c_lo = max(np.ceil((xl[b] + corner_frac * W - x0_m) * sx), 0.0)
        c_hi = min(np.floor((xr[b] - corner_frac * W - x0_m) * sx), float(n_cols - 1))
        hx = max(2.0, np.rint(search_frac * W * sx))
        hz = max(2.0, np.rint(search_frac_z * L * sz))
        mx = max(1.0, min(np.rint(moment_px * sx / px_x), np.floor(W * sx / 3)))
        mz = max(1.0, min(np.rint(moment_px * sz / px_z), np.floor(L * sz / 3)))
        for k in range(4):
            acr = k < 2
            pos = (xl[b], xr[b], zn[b], zf[b])[k]
            origin, scale = (x0_m, sx) if acr else (z0_m, sz)
            half, m = (hx, mx) if acr else (hz, mz)
            lo, hi = (r_lo, r_hi) if acr else (c_lo, c_hi)
            n_len = float(n_cols if acr else n_rows)
            centre = np.rint((pos - origin) * scale)
            p0 = max(0.0, centre - half - m - 1)
            p1 = min(n_len, centre + half + m + 2)
            if hi >= lo and p1 - p0 >= 2 * m + 4:
                index[n] = 4 * b + k
                across[n] = acr
                lo_out[n], hi_out[n] = int(lo), int(hi)
                start[n], n_pos[n], moment[n] = int(p0), int(p1 - p0), int(m)
                sign[n] = 1.0 if k % 2 == 0 else -1.0
                n += 1
    return (index[:n].copy(), across[:n].copy(), lo_out[:n].copy(), hi_out[:n].copy(),
            start[:n].copy(), n_pos[:n].copy(), moment[:n].copy(), sign[:n].copy())


_warm = False


def warm_up() -> None:
    """Load (or compile) every kernel now, with the argument types the detector passes: numba
    loads a kernel's cached machine code at its first call, so without this the first frame
    with a marker (the first to reach stages 5-6) would carry that cost (0.1-2 s; a compile
    when the cache is stale). Called once per process by ``MarkerDetector``'s constructor."""
    global _warm
    if _warm:
        return
    f32 = np.zeros((8, 8), np.float32)
    i1 = np.zeros(1, np.int64)
    f1 = np.zeros(1)
    edge_points(f32, np.ones((8, 8), np.bool_), np.eye(3), 0.0, 0.0, 1.0, 1.0, i1,
                np.ones(1, np.bool_), i1, i1, i1, np.full(1, 6, np.int64), np.ones(1, np.int64),
                np.ones(1), np.ones(1), f1, 5.0)
    box_sums(f32, np.ones((8, 8), np.bool_), True, i1, i1, i1, i1)
    side_table(f1, f1 + 1.0, f1, f1 + 1.0, 0.0, 0.0, 1.0, 1.0, 8, 8, 1.0, 1.0, 0.15, 0.35, 0.2,
               1.5)
    bar_contrasts(f32, np.ones((8, 8), np.bool_), True, 0.0, 0.0, 1.0, 1.0, f1, f1 + 1.0, f1,
                  f1 + 1.0)
    i16 = np.zeros(1, np.int16)
    finish_extrema(i1, i1, i16, i16, i16, True)
    seg = np.zeros((1, 2))
    clamping(seg, seg, seg, seg, seg, seg, 3.0, 0.5)
    nearest_pairs(seg, seg + 1.0, seg, seg + 1.0, 3, 2.0, 400.0, 0.3)
    sP, sd, _, _ = side_line_samples(np.eye(3), 0.0, np.linspace(0.0, 1.0, 4), np.arange(9.0))
    side_line_fit(np.zeros((4, 9), np.float32), np.arange(9.0), sP, sd, 1, 0.5, 3, 8.0, 2)
    column_extrema(np.zeros((8, 8), np.int16), np.ones((1, 2), np.intp), 0, 0, 1, 7, 1, 7, 1,
                   6, 2, np.zeros((1, 1), np.int32), -1, 16)
    pts = np.array([[0.0, 0.0], [1.0, 0.1], [2.0, 0.0]])
    c, d, nrm, sigma, n, S = fit_lines(pts, np.zeros(3, np.int64), 2, 2)
    line_corners(c, d, nrm, sigma, n, S, np.zeros(1, np.int64), np.ones(1, np.int64), 0.05)
    P = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    try:
        pnp_gauss_newton(np.eye(3), np.eye(3), np.array([0.5, -1.0, -5.0]), P, uv,
                         np.tile(np.eye(2), (4, 1, 1)), 1, 1e-10)
    except np.linalg.LinAlgError:
        pass
    homography_lsq(np.ascontiguousarray(P[:, [0, 2]]), uv, 1)
    match_dp(np.full((2, 1, 3), np.inf), np.full((2, 1, 3, 2), -1, np.int64), f1,
             np.zeros((1, 1)), np.zeros((1, 1), np.bool_), np.zeros((1, 1, 2)), np.ones((1, 1)),
             np.ones((1, 2)), np.ones((2, 2)), 0.6, 1.0, 1)
    sorted_components(np.arange(3, dtype=np.int64), 10, 1)
    i2 = np.zeros((1, 2), np.int64)
    branch_vote(f1, f1, i1, i1, i1, i2, i1, 1.0, np.ones(1))
    _warm = True
