"""Compiled inner loops of the detector (numba, ``cache=True``).

Only loops whose per-element work is a handful of operations on short, data-dependent windows
or small systems live here: in numpy they are dozens of small array operations per call, each
paying the interpreter's fixed cost (~5-20 us) on arrays of a few thousand elements, which is
where stages 2-6 spent their time (docs/vision.md, "Speed"):

* :func:`edge_points` -- stage 5 edge search (numpy reference :func:`vision.refine._edge_points`),
* :func:`fit_lines`, :func:`line_corners` -- stage 5 side lines and their intersections,
* :func:`homography_lsq` -- the homography of the corners (as ``cv2.findHomography(.., 0)``),
* :func:`pnp_gauss_newton` -- stage 6 planar PnP iterations,
* :func:`match_dp` -- stage 4 dynamic programme,
* :func:`sorted_components` -- stage 2 chain labels.

Each computes what the numpy (or OpenCV) formulation it replaced computed, with the same
formulas; ``tests/test_vision_fast_paths.py`` checks them against such references.

The first call of a kernel in a fresh cache compiles it (a few seconds); the machine code is
cached next to this file (``__pycache__``) and loaded in later processes.
"""
from __future__ import annotations

import numba
import numpy as np

__all__ = ["edge_points", "fit_lines", "line_corners", "pnp_gauss_newton", "match_dp", "warm_up",
           "sorted_components", "homography_lsq"]


@numba.njit(cache=True, nogil=True)
def edge_points(img_c: np.ndarray, img_r: np.ndarray, valid: np.ndarray, H: np.ndarray,
                x0_m: float, z0_m: float, sx: float, sz: float,
                side_index: np.ndarray, across: np.ndarray, line_lo: np.ndarray,
                line_hi: np.ndarray, start: np.ndarray, n_pos: np.ndarray, moment: np.ndarray,
                sign: np.ndarray, top_px: np.ndarray, floor_frac: np.ndarray,
                min_strength: float):
    """Edge points of every side, one per top-view line crossing it (see
    :func:`vision.refine._edge_points`, the numpy reference of the same computation).

    Side ``s`` is searched on the top-view lines ``line_lo[s] .. line_hi[s]`` (rows of
    ``img_c`` when ``across[s]``, i.e. a side running along ``z_R``; else columns of
    ``img_r``), positions ``start[s] .. start[s] + n_pos[s] - 1`` along the line. Per line:
    forward differences ``d`` (times ``sign[s]``), their largest value away from the window
    ends by ``moment[s]``, rejected below ``min_strength`` grey levels per image px
    (``d * top_px[s]``) or where a sample is not ``valid``; two mean-shift steps of the
    centroid window ``+-moment[s]``; then the centroid of the differences weighed by their
    excess over ``floor_frac[s]`` of the window's largest, taken at the undistorted image
    positions (through ``H``) of the midpoints between samples.

    Returns ``(uv (n, 2), side (n,))`` of the lines that gave a point.
    """
    n_sides = side_index.shape[0]
    total = 0
    for s in range(n_sides):
        total += max(line_hi[s] - line_lo[s] + 1, 0)
    uv = np.empty((total, 2))
    out_side = np.empty(total, np.int64)
    n_out = 0
    for s in range(n_sides):
        npos = n_pos[s]
        D = npos - 1
        m = moment[s]
        sg = np.float32(sign[s])
        p0 = start[s]
        acr = across[s]
        img = img_c if acr else img_r
        d = np.empty(D, np.float32)
        for line in range(line_lo[s], line_hi[s] + 1):
            ok = True
            if acr:
                for j in range(npos):
                    if not valid[line, p0 + j]:
                        ok = False
                        break
                if not ok:
                    continue
                for j in range(D):
                    d[j] = sg * (img[line, p0 + j + 1] - img[line, p0 + j])
            else:
                for j in range(npos):
                    if not valid[p0 + j, line]:
                        ok = False
                        break
                if not ok:
                    continue
                for j in range(D):
                    d[j] = sg * (img[p0 + j + 1, line] - img[p0 + j, line])
            # strongest step away from the ends (first maximum, as numpy's argmax)
            k = m
            best = d[m]
            for j in range(m + 1, D - m):
                if d[j] > best:
                    best = d[j]
                    k = j
            if not (np.float32(best * np.float32(top_px[s])) >= min_strength):
                continue
            if not (k > m and k < D - m - 1):
                continue
            for _ in range(2):  # mean shift: centre the window on the centroid
                sw = 0.0
                swi = 0.0
                for o in range(-m, m + 1):
                    i = min(max(k + o, 0), D - 1)
                    w = float(max(d[i], np.float32(0.0)))
                    sw += w
                    swi += w * i
                if sw > 0:
                    c = swi / sw
                    k = int(min(max(np.rint(c), m), D - 1 - m))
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
    edge_points(f32, f32, np.ones((8, 8), np.bool_), np.eye(3), 0.0, 0.0, 1.0, 1.0, i1,
                np.ones(1, np.bool_), i1, i1, i1, np.full(1, 6, np.int64), np.ones(1, np.int64),
                np.ones(1), np.ones(1), f1, 5.0)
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
    _warm = True
