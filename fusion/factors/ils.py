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
    ``shift_cause`` names the one-signed error in those words (``"a bend"`` for a beam; the
    filter's barometer instance, keyed ``"baro"``, uses ``"a drift"``).

    **Correlated errors** (``correlated_sigma`` > 0, with ``correlation_s``; the barometer's
    instance on an autopilot's log or link, ``fusion.factors.baro``): the sensor's error is
    taken as the white part the filter models (in ``S``) plus a first-order Gauss-Markov part
    of standard deviation ``correlated_sigma`` (the measurement's unit) and time constant
    ``correlation_s`` that the filter does not model (cost: ~60 us per attempt against ~5 us
    white, 20 attempts). The whitened innovations of the last ``n`` attempts are then
    ``N(0, C)`` with ``C_ij = delta_ij + sigma_c^2 exp(-|t_i - t_j| / tau) / sqrt(S_i S_j)``
    (exact for that model at the attempts' own times and variances, given to :meth:`consistency`),
    so the mean-shift statistic is ``|sum z| / sqrt(sum C)`` over the last ``m`` (the same limits),
    and the NIS sum ``z^T z`` is compared with the quantile of Pearson's three-moment
    approximation ``c1 + (chi2(h) - h) sqrt(c2 / h)``, ``c_k = tr(C^k)``, ``h = c2^3 / c3^2``
    (exact in mean, variance and skewness; the chi-square(n) quantile itself when ``C = I``;
    at 1e-3 within 3.3 % of a Monte Carlo quantile where the two-moment scaled chi-square is
    1-18 % low, for ``C`` of 20 attempts at 10 and 25 Hz). ``correlated_sigma = 0`` (the
    default): the white test above, unchanged.
    """

    def __init__(self, stuck_samples: int, stuck_min_s: float, window: int, tail: float,
                 readmit_tail: float, shift_cause: str = "a bend", *,
                 correlated_sigma: float = 0.0, correlation_s: float = 0.0) -> None:
        from collections import deque

        from scipy import stats

        self.stuck_samples, self.stuck_min_ns = int(stuck_samples), int(stuck_min_s * 1e9)
        self.window = int(window)
        self.shift_cause = str(shift_cause)
        sigma_c, tau = float(correlated_sigma), float(correlation_s)
        if not (math.isfinite(sigma_c) and sigma_c >= 0.0 and math.isfinite(tau) and tau >= 0.0):
            raise ValueError("correlated_sigma and correlation_s must be finite and >= 0, got "
                             f"{correlated_sigma!r}, {correlation_s!r}")
        if sigma_c > 0.0 and tau <= 0.0:
            raise ValueError("a correlated error (correlated_sigma > 0) needs correlation_s > 0")
        self.correlated_sigma, self.correlation_s = sigma_c, tau
        self._tail, self._readmit_tail = float(tail), float(readmit_tail)
        self._td: dict[str, deque] = {}  # beam -> (t s, 1 / sqrt(S)) of the NIS window's attempts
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
        self._td.clear()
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

    def consistency(self, beam: str, nis: float, z: float | None = None, *,
                    t_ns: int | None = None, variance: float | None = None
                    ) -> tuple[bool, str | None]:
        """(the beam is rejected as inconsistent, a state change's words or None) after one
        attempt with normalised innovation squared ``nis`` and, when given, whitened innovation
        ``z = nu / sqrt(S)`` (its sign: the signed mean-shift test). A monitor of correlated
        errors (``correlated_sigma`` > 0) also needs the attempt's time ``t_ns`` and innovation
        variance ``variance`` (``S``); without them it raises ValueError."""
        if self.window <= 0 or not math.isfinite(nis):
            return beam in self.inconsistent, None
        correlated = self.correlated_sigma > 0.0
        if correlated and (t_ns is None or variance is None or not variance > 0.0):
            raise ValueError(f"{beam}: a correlated-error monitor needs t_ns and a positive "
                             f"variance, got {t_ns!r}, {variance!r}")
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
        cov = None  # C of the NIS window's attempts (correlated errors only)
        if correlated:
            td = self._td.get(beam)
            if td is None:
                td = self._td[beam] = self._deque(maxlen=self.window)
            td.append((t_ns * 1e-9, 1.0 / math.sqrt(float(variance))))
            cov = self._correlation(td)
        if beam not in self.inconsistent:
            limit = self._limit if cov is None else self._quadratic_form_quantile(cov, self._tail)
            if len(h) == self.window and total > limit:
                self.inconsistent.add(beam)
                self._since[beam] = 0
                what = (f"the chi-square({self.window}) limit" if cov is None else
                        f"the correlated-error limit (sigma_c "
                        f"{self.correlated_sigma:g}, tau {self.correlation_s:g} s)")
                return True, (f"{beam} inconsistent: sum of the last {self.window} NIS {total:.1f} "
                              f"above {what} {limit:.1f} "
                              "(innovations not white); rejected until a window is consistent")
            shift = self._mean_shift(zs, cov)
            if shift is not None:
                m, g, sd = shift
                self.inconsistent.add(beam)
                self._since[beam] = 0
                return True, (f"{beam} inconsistent: the last {m} whitened innovations sum to "
                              f"{g * sd:+.1f}, |sum| / {self._sd_words(m, sd)} = "
                              f"{abs(g):.2f} above "
                              f"{MEAN_SHIFT_LIMIT:g} (a persistent one-signed error: "
                              f"{self.shift_cause}); rejected until a window is consistent")
            return False, None
        self._since[beam] += 1
        readmit = (self._readmit if cov is None
                   else self._quadratic_form_quantile(cov, self._readmit_tail))
        sd = self._sum_sd(len(zs), cov)
        calm_sign = len(zs) < self.window or abs(sum(zs)) / sd < MEAN_SHIFT_READMIT
        if self._since[beam] >= self.window and total < readmit and calm_sign:
            self.inconsistent.discard(beam)
            sign = (f", |sum z| / {self._sd_words(len(zs), sd)} {abs(sum(zs)) / sd:.2f} "
                    f"below {MEAN_SHIFT_READMIT:g}" if len(zs) == self.window else "")
            return False, (f"{beam} consistent again: sum of the last {self.window} NIS "
                           f"{total:.1f} below {readmit:.1f}{sign}; readmitted")
        return True, None

    def _correlation(self, td) -> "np.ndarray":
        """``C`` (class docstring) of the attempts ``td`` ((t s, 1 / sqrt(S)), oldest first)."""
        t = np.fromiter((x[0] for x in td), float, len(td))
        d = np.fromiter((x[1] for x in td), float, len(td))
        C = np.exp(-np.abs(t[:, None] - t[None, :]) / self.correlation_s)
        C *= self.correlated_sigma ** 2 * np.outer(d, d)
        C[np.diag_indices_from(C)] += 1.0
        return C

    @staticmethod
    def _quadratic_form_quantile(C: "np.ndarray", tail: float) -> float:
        """The upper ``tail`` quantile of ``z^T z``, ``z ~ N(0, C)`` (C symmetric): Pearson's
        three-moment chi-square approximation (class docstring)."""
        from scipy.special import chdtri

        c1, c2, c3 = float(np.trace(C)), float(np.sum(C * C)), float(np.sum((C @ C) * C))
        h = c2 ** 3 / c3 ** 2
        return c1 + (float(chdtri(h, tail)) - h) * math.sqrt(c2 / h)

    @staticmethod
    def _sum_sd(m: int, C: "np.ndarray | None") -> float:
        """Standard deviation of the sum of the last ``m`` whitened innovations."""
        if m <= 0:
            return 1.0
        return math.sqrt(m) if C is None else math.sqrt(float(C[-m:, -m:].sum()))

    @staticmethod
    def _sd_words(m: int, sd: float) -> str:
        return f"sqrt({m})" if sd == math.sqrt(m) else f"sd {sd:.2f}"

    def _mean_shift(self, zs, C: "np.ndarray | None" = None) -> tuple[int, float, float] | None:
        """(m, sum / sd, sd) of the first window length whose mean shift is above the limit
        (``sd``: the sum's standard deviation, ``sqrt(m)`` for white innovations; the last
        ``m`` of ``C`` when given)."""
        n = len(zs)
        for m in MEAN_SHIFT_WINDOWS:
            if m > self.window or m > n:
                break
            tail = sum(zs[k] for k in range(n - m, n))
            sd = self._sum_sd(m, C)
            g = tail / sd
            if abs(g) > MEAN_SHIFT_LIMIT:
                return m, g, sd
        return None
