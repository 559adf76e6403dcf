"""ILS localizer and glide-slope factors: the DDM of ``IlsGeometry`` at the ILS antenna.

Measurement equations (``datasets/sensors/ils.py`` / ``datasets.runway.IlsGeometry``)::

    p_IinR = R_NtoR (p_BinN + R_BtoN p_IinB)                    antenna in R, m
    loc:  alpha = atan2(x, z_loc - z)                             rad
          ddm_loc = 0.155 alpha / alpha_half + n                  > 0 right of course
    gs:   rho = hypot(x - x_gs, z - z_gs)
          eps = atan2(-y, rho) - theta                            rad
          ddm_gs = 0.0875 eps / (0.12 theta) + n                  > 0 above the path

(x, y, z) = p_IinR. Residual ``h(x) - ddm``. The factor uses the linear (unclipped) law; a
measurement at the receiver's saturation (``|ddm| >= DDM_SATURATION``) carries no position
information and is refused with ValueError. Jacobians, with ``w = z_loc - z``::

    d alpha / d(x, y, z) = (w, 0, x) / (x^2 + w^2)
    d eps / d(x, y, z)   = (y (x - x_gs) / rho, -rho, y (z - z_gs) / rho) / (rho^2 + y^2)
    d p_IinR / dX        = R_NtoR [-R_BtoN skew(p_IinB), R_BtoN]

Above the glide-slope antenna (``rho`` < 1 mm) the glide-slope angle is undefined: there
``rho`` is floored at 1 mm (never reached on an approach, which ends before the antenna).
"""
from __future__ import annotations

import math

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from datasets.runway import (
    DDM_SATURATION, GS_DDM_AT_HALF_SECTOR, LOC_DDM_AT_HALF_SECTOR, IlsGeometry,
)
from fusion.factors._common import as_noise, pose_parts, rotation, skew, vector

__all__ = ["localizer_model", "glideslope_model", "localizer_factor", "glideslope_factor",
           "IlsBeamMonitor"]

_RHO_FLOOR_M = 1e-3
#: the signed mean-shift test of :class:`IlsBeamMonitor`: lengths m of the windows of whitened
#: innovations whose ``|sum z| / sqrt(m)`` is tested (each at most the consistency window)
MEAN_SHIFT_WINDOWS = (5, 10, 20)
#: ... declared inconsistent above this (N(0, 1) under white innovations: two-sided 6.8e-6 per
#: test; the largest on 18 nominal approaches, 20 776 attempts: 3.78 localizer, 1.97 glide slope)
MEAN_SHIFT_LIMIT = 4.5
#: ... readmitted only with ``|sum z| / sqrt(window)`` below this too (two-sided 0.05)
MEAN_SHIFT_READMIT = 1.96


def _antenna_inR(
    R_NtoR: np.ndarray, R_BtoN: np.ndarray, p_BinN_m: np.ndarray, p_IinB_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    p_R = R_NtoR @ (p_BinN_m + R_BtoN @ p_IinB_m)
    R_BtoR = R_NtoR @ R_BtoN
    J = np.empty((3, 6))
    J[:, :3] = -R_BtoR @ skew(p_IinB_m)
    J[:, 3:] = R_BtoR
    return p_R, J


def localizer_model(
    ils: IlsGeometry, R_NtoR: np.ndarray, R_BtoN: np.ndarray, p_BinN_m: np.ndarray,
    p_IinB_m: np.ndarray,
) -> tuple[float, np.ndarray]:
    """``(ddm_loc, J (1, 6))``: unclipped localizer DDM at the antenna and its Jacobian."""
    p, J_p = _antenna_inR(R_NtoR, R_BtoN, p_BinN_m, p_IinB_m)
    x, z = p[0], p[2]
    w = ils.end_z_m + ils.localizer_beyond_end_m - z
    alpha = math.atan2(x, w)
    gain = LOC_DDM_AT_HALF_SECTOR / ils.loc_half_sector_rad
    r2 = x * x + w * w
    d_alpha = np.array([w / r2, 0.0, x / r2])
    return gain * alpha, (gain * d_alpha @ J_p).reshape(1, 6)


def glideslope_model(
    ils: IlsGeometry, R_NtoR: np.ndarray, R_BtoN: np.ndarray, p_BinN_m: np.ndarray,
    p_IinB_m: np.ndarray,
) -> tuple[float, np.ndarray]:
    """``(ddm_gs, J (1, 6))``: unclipped glide-slope DDM at the antenna and its Jacobian."""
    p, J_p = _antenna_inR(R_NtoR, R_BtoN, p_BinN_m, p_IinB_m)
    gs = ils.p_GSinR_m
    dx, y, dz = p[0] - gs[0], p[1], p[2] - gs[2]
    rho = max(math.hypot(dx, dz), _RHO_FLOOR_M)
    eps = math.atan2(-y, rho) - ils.glide_path_rad
    gain = GS_DDM_AT_HALF_SECTOR / ils.gs_half_sector_rad
    s2 = rho * rho + y * y
    d_eps = np.array([y * dx / rho, -rho, y * dz / rho]) / s2
    return gain * eps, (gain * d_eps @ J_p).reshape(1, 6)


def _ils_factor(model, beam: str, x_key, ils, R_NtoR, p_IinB_m, ddm, noise):
    if not isinstance(ils, IlsGeometry):
        raise ValueError(f"ils_geometry must be an IlsGeometry, got {type(ils).__name__}")
    R_NR = rotation(R_NtoR, "R_NtoR")
    lever = vector(p_IinB_m, 3, "p_IinB_m")
    z = float(ddm)
    if not math.isfinite(z):
        raise ValueError(f"measurement {beam} DDM is not finite: {z}")
    if abs(z) >= DDM_SATURATION:
        raise ValueError(
            f"{beam} DDM {z} is at the receiver saturation (+-{DDM_SATURATION}): no position "
            "information"
        )

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        R, p = pose_parts(values.atPose3(this.keys()[0]))
        h, J = model(ils, R_NR, R, p, lever)
        if jacobians is not None:
            jacobians[0] = J
        return np.array([h - z])

    return gtsam.CustomFactor(as_noise(noise, 1, f"ILS {beam}"), [x_key], error)


def localizer_factor(
    x_key: int, ils_geometry: IlsGeometry, R_NtoR: ArrayLike, p_IinB_m: ArrayLike, ddm: float,
    noise,
) -> gtsam.NonlinearFactor:
    """Localizer DDM on pose ``x_key``; ``noise``: 1-D gtsam model or sigma in DDM.

    Raises:
        ValueError: NaN/saturated DDM, bad geometry/rotation/lever arm or noise.
    """
    return _ils_factor(localizer_model, "localizer", x_key, ils_geometry, R_NtoR, p_IinB_m,
                       ddm, noise)


def glideslope_factor(
    x_key: int, ils_geometry: IlsGeometry, R_NtoR: ArrayLike, p_IinB_m: ArrayLike, ddm: float,
    noise,
) -> gtsam.NonlinearFactor:
    """Glide-slope DDM on pose ``x_key``; ``noise``: 1-D gtsam model or sigma in DDM.

    Raises:
        ValueError: NaN/saturated DDM, bad geometry/rotation/lever arm or noise.
    """
    return _ils_factor(glideslope_model, "glide slope", x_key, ils_geometry, R_NtoR, p_IinB_m,
                       ddm, noise)


class IlsBeamMonitor:
    """Checks of each ILS beam's output beyond the single-measurement gate.

    ILS errors are not white: beam bends (multipath off buildings and terrain) are errors of
    0.01-0.05 DDM varying with the distance over hundreds of metres, a receiver that lost the
    signal without its flag holds the last value. The white-noise-plus-slow-state model of the
    filter (``loc_sigma_ddm``, ``ils_bias_*``) fits neither, and each single innovation can stay
    inside the 5-sigma gate while the smoother follows the wrong beam with a confident
    covariance (NEES 11-15 instead of 6 in ``docs/reliability.md``). Two checks per beam:

    * **stuck value** (:meth:`stuck`): the DDM repeats bit-identically for ``stuck_samples``
      samples spanning at least ``stuck_min_s``; a live beam's receiver noise never repeats a
      float exactly. Rejected (``stuck_value``) until the value changes.
    * **windowed consistency** (:meth:`consistency`): ``sum(NIS)`` over the last ``window``
      attempts (fused, gated or rejected by this test: the innovation against the estimate is
      computed for each) against ``chi2(window)``. Above the quantile of ``tail`` the beam is
      *inconsistent* and rejected (``inconsistent``); it is readmitted once ``window`` attempts
      since then sum below the quantile of ``readmit_tail``. While rejected, the innovations
      are against an estimate that does not use the beam, so the test keeps watching it.
    * **signed mean shift** (the same method, given the whitened innovation
      ``z = nu / sqrt(S)``): a bend is a slowly varying error of one sign, which the smoother
      partly follows, so each innovation stays small (1-2 sigma) but they keep their sign.
      ``|sum of the last m z| / sqrt(m)`` is N(0, 1) for white innovations (a GLR of a mean
      shift over the last ``m`` attempts, ``m`` in :data:`MEAN_SHIFT_WINDOWS` up to
      ``window``); above :data:`MEAN_SHIFT_LIMIT` the beam is *inconsistent* too, and it is
      readmitted only when the readmission window also has ``|sum z| / sqrt(window)`` below
      :data:`MEAN_SHIFT_READMIT` (a window that passes through a bend's zero crossing no
      longer readmits a beam whose innovations were all of one sign).

    Each state change is returned as words for the filter's event (``None`` otherwise).
    """

    def __init__(self, stuck_samples: int, stuck_min_s: float, window: int, tail: float,
                 readmit_tail: float) -> None:
        from collections import deque

        from scipy import stats

        self.stuck_samples, self.stuck_min_ns = int(stuck_samples), int(stuck_min_s * 1e9)
        self.window = int(window)
        self._limit = float(stats.chi2.isf(tail, self.window)) if self.window else math.inf
        self._readmit = float(stats.chi2.isf(readmit_tail, self.window)) if self.window else math.inf
        self._last: dict[str, tuple[float, int, int, int]] = {}  # beam -> (ddm, count, first t, last t)
        self._stuck: set[str] = set()
        self._nis: dict[str, deque] = {}
        self._z: dict[str, deque] = {}  # beam -> the last ``window`` whitened innovations
        self._deque = deque
        self._since: dict[str, int] = {}  # beam -> attempts since it was declared inconsistent
        self.inconsistent: set[str] = set()

    @property
    def rejected_beams(self) -> frozenset[str]:
        """The beams rejected now, by either check."""
        return frozenset(self._stuck | self.inconsistent)

    def reset(self) -> None:
        """Forget the consistency test's innovations and verdicts (the filter re-initialised:
        they were against a state it dropped); the stuck-value check keeps its memory."""
        self._nis.clear()
        self._z.clear()
        self._since.clear()
        self.inconsistent.clear()

    def stuck(self, beam: str, t_ns: int, ddm: float) -> tuple[bool, str | None]:
        """(the value is stuck, a state change's words or None) for one valid sample."""
        if self.stuck_samples <= 0:
            return False, None
        last = self._last.get(beam)
        if last is not None and t_ns <= last[3]:
            return last[1] >= self.stuck_samples and last[3] - last[2] >= self.stuck_min_ns, None
        if last is not None and last[0] == ddm:
            n, t0 = last[1] + 1, last[2]
        else:
            n, t0 = 1, t_ns
        self._last[beam] = (ddm, n, t0, t_ns)
        is_stuck = n >= self.stuck_samples and t_ns - t0 >= self.stuck_min_ns
        change = None
        if is_stuck and beam not in self._stuck:
            self._stuck.add(beam)
            change = (f"{beam} stuck: DDM {ddm!r} repeated bit-identically {n} times over "
                      f"{(t_ns - t0) / 1e9:.2f} s since t={t0} ns; rejected until it changes")
        elif not is_stuck and beam in self._stuck and n == 1:
            self._stuck.discard(beam)
            change = f"{beam} no longer stuck: DDM changed to {ddm!r} at t={t_ns} ns"
        return is_stuck, change

    def consistency(self, beam: str, nis: float, z: float | None = None) -> tuple[bool, str | None]:
        """(the beam is rejected as inconsistent, a state change's words or None) after one
        attempt with normalised innovation squared ``nis`` and, when given, whitened innovation
        ``z = nu / sqrt(S)`` (its sign: the signed mean-shift test)."""
        if self.window <= 0 or not math.isfinite(nis):
            return beam in self.inconsistent, None
        h = self._nis.get(beam)
        if h is None:
            h = self._nis[beam] = self._deque(maxlen=self.window)
        h.append(float(nis))
        total = sum(h)
        zs = self._z.get(beam)
        if zs is None:
            zs = self._z[beam] = self._deque(maxlen=self.window)
        if z is not None and math.isfinite(z):
            zs.append(float(z))
        elif zs:
            zs.clear()  # a gap in the signed record: the mean test starts again
        if beam not in self.inconsistent:
            if len(h) == self.window and total > self._limit:
                self.inconsistent.add(beam)
                self._since[beam] = 0
                return True, (f"{beam} inconsistent: sum of the last {self.window} NIS {total:.1f} "
                              f"above the chi-square({self.window}) limit {self._limit:.1f} "
                              "(innovations not white); rejected until a window is consistent")
            shift = self._mean_shift(zs)
            if shift is not None:
                m, g = shift
                self.inconsistent.add(beam)
                self._since[beam] = 0
                return True, (f"{beam} inconsistent: the last {m} whitened innovations sum to "
                              f"{g * math.sqrt(m):+.1f}, |sum| / sqrt({m}) = {abs(g):.2f} above "
                              f"{MEAN_SHIFT_LIMIT:g} (a persistent one-signed error: a bend); "
                              "rejected until a window is consistent")
            return False, None
        self._since[beam] += 1
        calm_sign = len(zs) < self.window or abs(sum(zs)) / math.sqrt(len(zs)) < MEAN_SHIFT_READMIT
        if self._since[beam] >= self.window and total < self._readmit and calm_sign:
            self.inconsistent.discard(beam)
            sign = (f", |sum z| / sqrt({self.window}) {abs(sum(zs)) / math.sqrt(len(zs)):.2f} "
                    f"below {MEAN_SHIFT_READMIT:g}" if len(zs) == self.window else "")
            return False, (f"{beam} consistent again: sum of the last {self.window} NIS "
                           f"{total:.1f} below {self._readmit:.1f}{sign}; readmitted")
        return True, None

    def _mean_shift(self, zs) -> tuple[int, float] | None:
        """(m, sum / sqrt(m)) of the first window length whose mean shift is above the limit."""
        n = len(zs)
        for m in MEAN_SHIFT_WINDOWS:
            if m > self.window or m > n:
                break
            tail = sum(zs[k] for k in range(n - m, n))
            g = tail / math.sqrt(m)
            if abs(g) > MEAN_SHIFT_LIMIT:
                return m, g
        return None
