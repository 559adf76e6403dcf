"""Integrity monitoring: solution separation over a bank of filters, FDE, protection levels.

    mon = IntegrityMonitor(FusionOptions(), IntegrityOptions(), runway, metadata, cameras)
    for record in log:                      # arrival order
        for out in mon.push(record):        # the published solution's StateEstimate /
            ...                             # SmoothedState / AidStatus / FilterEvent, plus
    tail = mon.finish()                     # IntegrityStatus and IntegrityEvent
    mon.counts                              # {sensor: {"fused": n, "rejected": {reason: n}}}

**Bank.** The *published* solution fuses every sensor not excluded yet (set ``E``, empty at
the start); for each monitored sensor ``j`` not in ``E`` a *sub-solution* fuses everything but
``E ∪ {j}``. Each solution is its own :class:`fusion.filter.NavigationFilter` (or
:class:`fusion.ekf.EkfFilter`, ``sub_estimator``) fed the same records in the same order; a
solution never sees the records of the sensors it excludes, except until it is initialised
(the filter starts only from a GNSS or a vision fix: the GNSS-excluded sub-solution starts from
the first GNSS fix with the filter's loose prior and never sees GNSS again).

**Separation** at each decision epoch (``status_period_s``, on the IMU clock), from the current
states of the same IMU sample, positions in the runway frame R on the axes ``q`` = lateral,
longitudinal, vertical::

    dx_j = x_0 - x_j,    sigma_ss,j,q^2 = max(P_j,qq - P_0,qq, (rho sigma_j,q)^2, floor^2)
    T_j,q = K_fa sigma_ss,j,q,          K_fa = Q^-1(P_FA / (2 * 3 * N))
    detection: |dx_j,q| > T_j,q for some j, q   (or an innovation test of the published fails)

(``rho = separation_relative_floor``, 1 by default: the filters' marginals are not nested
enough for ``P_j - P_0`` alone, measured in ``docs/integrity.md``.)

**Protection levels** (union bound over the fault-free hypothesis and the N single-sensor
faults, risk ``I`` split evenly between horizontal and vertical, the horizontal half evenly
between its two axes, each hypothesis ``1 / (N + 1)`` of its axis' share)::

    PL_q = max(K_ff,q sigma_0,q,  max_j (T_j,q + K_md,j,q sigma_j,q))
    K_ff,q = Q^-1(I_q / (2 (N + 1))),   K_md,j,q = Q^-1(min(1/2, I_q / (2 (N + 1) p_j)))
    HPL = sqrt(PL_lat^2 + PL_lon^2),    VPL = PL_vert

**Innovation tests.** Per solution and sensor, the normalised innovation squared of every
attempt that computed one (fused or gated), ``NIS = nu^T S^-1 nu``, summed over the last
``innovation_window_s`` of capture time, against ``chi2_n^-1(1 - innovation_false_alert_probability)``
with ``n`` the summed dimensions; ``ratio > 1`` is inconsistent. GNSS also gets a test of its
position against its own velocity (:class:`GnssConsistency`), which sees a slow ramp the
filter follows, and a sequential test of a position ramp of unknown onset and slope against
that velocity (:class:`GnssRampTest`, a GLR with the receiver's correlated error modelled,
horizontal and vertical separately, thresholds from the nominal distribution).

**Decisions** (after ``settling_s`` of every solution's estimates). Evidence against sensor
``j``: ``max(separation ratio, innovation ratio of j in the published solution)``; a
separation-only evidence must persist ``confirm_s`` (covariances are refreshed every
``covariance_period_s``, a fresh one against a stale one is not a fault). On a detection, the
candidates are the monitored sensors whose sub-solution is consistent (every innovation ratio
<= 1) and whose evidence is > 1. Sensor ``j`` is excluded only when it is the one candidate
*and* a test of ``j`` itself failed (its innovation test in the published solution, or the
GNSS consistency or ramp test): a separation alone is symmetric, sub-solution ``j`` differs from the
published one as much when ``j`` is faulty as when a sensor the sub-solution leans on without
``j`` is (the published one hides that fault behind ``j``: ILS beam bends separate the
GNSS-excluded sub-solution while GNSS holds the published one). Two candidates are ambiguous.
Then the fault stays detected, not excluded, until the tests single one sensor out: an alert
while an innovation test of the published solution fails; a separation-only detection enters
the PLs with the measured separation (which bound every single-fault hypothesis). The
excluded sensor's sub-solution becomes the published one and the sensor's records go to no
filter for the rest of the run. The other solutions fused the faulty sensor and are dropped; by
default no new sub-solutions are built (``rebuild_after_exclusion``), so afterwards the PLs are
the fault-free bound of the published solution and a second fault is detected by the innovation
tests only (alert, no exclusion); that detection disproves the PLs' fault-free assumption (a
second fault, or a wrong exclusion), so its alert is held for the rest of the run
(``latch_after_exclusion``).

**Alerts** once the monitor has been available: a protection level above its alert limit or not
computable, a detected fault not excluded (unless separation-only with the whole bank), or a
latched alert. Every decision is an
:class:`~fusion.outputs.IntegrityEvent` with the numbers behind it; ``docs/integrity.md`` has
the derivation and the measured figures.
"""
from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pydantic
from scipy import stats

from datasets import config
from datasets.errors import ConfigError
from datasets.frames import R_from_quat_wxyz
from datasets.records import (
    BaroSample, CameraExposure, CameraFrame, GnssFix, IlsDeviation, ImuSample, Record, VisionFix,
)
from fusion.options import FusionOptions
from fusion.outputs import (
    AidStatus, FilterEvent, IntegrityEvent, IntegrityStatus, Reason, SmoothedState, StateEstimate,
)

log = logging.getLogger("runwaynav.integrity")

NS = 1_000_000_000
#: operation -> (horizontal, vertical) alert limit, m; ``"user"`` takes the options' limits
ALERT_LIMITS: dict[str, tuple[float, float]] = {
    "lpv-200": (40.0, 35.0),
    "gls-cat-i": (40.0, 10.0),
}
OPERATIONS = (*ALERT_LIMITS, "user")
#: monitored sensors and the records each one owns (camera exposures and frames go with vision)
SENSOR_RECORDS: dict[str, tuple[type, ...]] = {
    "gnss": (GnssFix,),
    "ils": (IlsDeviation,),
    "baro": (BaroSample,),
    "vision": (VisionFix, CameraExposure, CameraFrame),
}
#: aid-status sensor names (``fusion.outputs.Sensor``) of each monitored sensor
SENSOR_AIDS: dict[str, tuple[str, ...]] = {
    "gnss": ("gnss", "gnss_velocity"),
    "ils": ("ils_localizer", "ils_glideslope"),
    "baro": ("baro",),
    "vision": ("vision",),
}
_AID_OWNER = {aid: s for s, aids in SENSOR_AIDS.items() for aid in aids}
#: axes of the separation and the protection levels, in the runway frame R
AXES = ("lateral", "longitudinal", "vertical")
#: ``AidStatus.reason`` of a record withheld from the published solution (sensor excluded)
EXCLUDED_REASON = "integrity_excluded"
#: default thresholds of the GNSS ramp GLR (:class:`GnssRampTest`), horizontal (chi2_2) and
#: vertical (chi2_1) statistic, set from the nominal distribution (``docs/integrity.md``)
GNSS_RAMP_THRESHOLDS = (28.0, 23.5)


# --------------------------------------------------------------------------------------------
# options
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IntegrityOptions:
    """Settings of :class:`IntegrityMonitor` (``docs/integrity.md``).

    Attributes:
        operation: ``"lpv-200"`` (HAL 40 m, VAL 35 m), ``"gls-cat-i"`` (40 m, 10 m) or ``"user"``
            (``hal_m`` / ``val_m``).
        hal_m, val_m: alert limits of ``"user"``, m (ignored otherwise).
        integrity_risk: probability of hazardously misleading information the protection levels
            are computed for, per approach (1e-7: the ARAIM allocation within LPV-200's 2e-7),
            split evenly between horizontal and vertical.
        false_alert_probability: probability of a false detection per decision epoch by the
            separation tests (4e-6, as ARAIM), split over the sub-solutions and the three axes.
        fault_probability: prior probability of a fault of each monitored sensor per approach.
        innovation_window_s: window of the chi-square innovation tests, s of capture time.
        innovation_false_alert_probability: tail probability of each innovation test.
        monitored: sensors that get a sub-solution excluding them (and can be excluded).
        exclusion: exclude an identified faulty sensor and continue (False: detection only).
        sub_estimator: ``"graph"`` (NavigationFilter) or ``"ekf"`` (EkfFilter) for the
            sub-solutions; the published solution starts as the graph filter.
        sub_node_spacing_s: grid node spacing of the graph sub-solutions (None: the fusion
            options'); a coarser grid makes them cheaper.
        covariance_period_s: the covariance of the newest node is refreshed at least this often
            in every solution (the protection levels use it), s.
        status_period_s: decision epochs (and ``IntegrityStatus``) on multiples of this, s.
        separation_sigma_floor_m: absolute lower bound of ``sigma_ss`` (a sensor without data
            gives ``P_j = P_0``), m.
        separation_relative_floor: lower bound of ``sigma_ss / sigma_j``. The marginals of
            separately run filters are not exactly nested: measured, ``P_j <= P_0`` on axes the
            excluded sensor hardly observes while the estimates differ by ~0.5-2 sigma_j (see
            ``docs/integrity.md``); 1 takes ``sigma_ss >= sigma_j`` (the separation of two
            solutions whose correlation is not trusted), which costs little where it matters:
            where ``P_j >> P_0`` the two agree.
        history_s: records kept to rebuild the sub-solutions after an exclusion, s (only with
            ``rebuild_after_exclusion``).
        confirm_s: a separation-only detection must persist this long (each solution's node
            covariance is refreshed every ``covariance_period_s``: a separation with one fresh
            and one stale covariance is not a fault); innovation detections are immediate, s.
        settling_s: no decision before every solution has been initialised this long, s.
        gnss_consistency: run the GNSS position-velocity consistency test
            (:class:`GnssConsistency`; evidence against GNSS like an innovation test).
        gnss_consistency_window_s: its window, s.
        gnss_consistency_false_alert_probability: its tail probability per fix.
        gnss_ramp_test: run the GNSS ramp GLR (:class:`GnssRampTest`: the position against the
            receiver's velocity, slope and onset estimated jointly; evidence against GNSS like
            an innovation test, horizontal and vertical separately).
        gnss_ramp_window_s: its window, s.
        gnss_ramp_threshold_h, gnss_ramp_threshold_v: its thresholds on the horizontal
            (chi2_2 per onset) and vertical (chi2_1 per onset) statistic, set from the nominal
            distribution of its maximum over approaches (``docs/integrity.md``).
        rebuild_after_exclusion: after an exclusion, rebuild the sub-solutions of the remaining
            sensors (excluding two sensors each) by replaying ``history_s`` of records. Off by
            default: measured, the doubly-excluded graph filters are not consistent enough
            (see ``docs/integrity.md``); without them the monitor continues with the published
            solution's innovation tests only (a second fault is detected, never excluded).
        latch_after_exclusion: a fault detected after an exclusion that no sub-solution can
            exclude keeps the alert for the rest of the run (not released by ``fault_cleared``):
            the protection levels then assume the remaining sensors fault-free, which that
            detection has disproved (a second fault, or the exclusion was the wrong one).
    """

    operation: str = "lpv-200"
    hal_m: float | None = None
    val_m: float | None = None
    integrity_risk: float = 1e-7
    false_alert_probability: float = 4e-6
    fault_probability: float = 1e-4
    innovation_window_s: float = 1.0
    innovation_false_alert_probability: float = 1e-6
    monitored: tuple[str, ...] = ("gnss", "ils", "baro", "vision")
    exclusion: bool = True
    sub_estimator: str = "graph"
    sub_node_spacing_s: float | None = None
    covariance_period_s: float = 0.5
    status_period_s: float = 0.1
    separation_sigma_floor_m: float = 0.05
    separation_relative_floor: float = 1.0
    history_s: float = 300.0
    confirm_s: float = 0.6
    settling_s: float = 1.0
    gnss_consistency: bool = True
    gnss_consistency_window_s: float = 2.0
    gnss_consistency_false_alert_probability: float = 1e-5
    gnss_ramp_test: bool = True
    gnss_ramp_window_s: float = 6.0
    gnss_ramp_threshold_h: float = GNSS_RAMP_THRESHOLDS[0]
    gnss_ramp_threshold_v: float = GNSS_RAMP_THRESHOLDS[1]
    rebuild_after_exclusion: bool = False
    latch_after_exclusion: bool = True

    def __post_init__(self) -> None:
        if self.operation not in OPERATIONS:
            raise ValueError(f"operation must be one of {', '.join(OPERATIONS)} (got {self.operation!r})")
        if self.operation == "user":
            for name in ("hal_m", "val_m"):
                v = getattr(self, name)
                if v is None or not (math.isfinite(v) and v > 0):
                    raise ValueError(f"{name} must be a positive number for operation 'user'")
        for name in ("integrity_risk", "false_alert_probability", "fault_probability",
                     "innovation_false_alert_probability", "gnss_consistency_false_alert_probability"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 < v < 0.5):
                raise ValueError(f"{name} must be within (0, 0.5) (got {v!r})")
        unknown = [s for s in self.monitored if s not in SENSOR_RECORDS]
        if unknown or len(set(self.monitored)) != len(self.monitored):
            raise ValueError(f"monitored must name distinct sensors of {', '.join(SENSOR_RECORDS)} "
                             f"(got {', '.join(self.monitored) or 'none'})")
        if self.sub_estimator not in ("graph", "ekf"):
            raise ValueError(f"sub_estimator must be 'graph' or 'ekf' (got {self.sub_estimator!r})")
        for name in ("innovation_window_s", "covariance_period_s", "status_period_s",
                     "separation_sigma_floor_m", "history_s", "confirm_s", "settling_s",
                     "gnss_consistency_window_s", "gnss_ramp_window_s", "gnss_ramp_threshold_h",
                     "gnss_ramp_threshold_v"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0 (got {v!r})")
        if not 0.0 <= self.separation_relative_floor <= 1.0:
            raise ValueError("separation_relative_floor must be within [0, 1]")
        if self.sub_node_spacing_s is not None and not 0.005 <= self.sub_node_spacing_s <= 1.0:
            raise ValueError("sub_node_spacing_s must be within [0.005, 1] s")

    @property
    def limits_m(self) -> tuple[float, float]:
        """(HAL, VAL) of the operation, m."""
        if self.operation == "user":
            return float(self.hal_m), float(self.val_m)  # type: ignore[arg-type]
        return ALERT_LIMITS[self.operation]


class _Integrity(config.Schema):
    operation: Literal["lpv-200", "gls-cat-i", "user"] = "lpv-200"
    hal_m: float | None = pydantic.Field(None, gt=0, le=1e4, allow_inf_nan=False)
    val_m: float | None = pydantic.Field(None, gt=0, le=1e4, allow_inf_nan=False)
    integrity_risk: float = pydantic.Field(1e-7, gt=0, lt=0.5, allow_inf_nan=False)
    false_alert_probability: float = pydantic.Field(4e-6, gt=0, lt=0.5, allow_inf_nan=False)
    fault_probability: float = pydantic.Field(1e-4, gt=0, lt=0.5, allow_inf_nan=False)
    innovation_window_s: float = pydantic.Field(1.0, gt=0, le=60, allow_inf_nan=False)
    innovation_false_alert_probability: float = pydantic.Field(1e-6, gt=0, lt=0.5, allow_inf_nan=False)
    monitored: list[Literal["gnss", "ils", "baro", "vision"]] = ["gnss", "ils", "baro", "vision"]
    exclusion: bool = True
    sub_estimator: Literal["graph", "ekf"] = "graph"
    sub_node_spacing_s: float | None = pydantic.Field(None, ge=0.005, le=1.0, allow_inf_nan=False)
    covariance_period_s: float = pydantic.Field(0.5, gt=0, le=60, allow_inf_nan=False)
    status_period_s: float = pydantic.Field(0.1, gt=0, le=60, allow_inf_nan=False)
    separation_sigma_floor_m: float = pydantic.Field(0.05, gt=0, le=100, allow_inf_nan=False)
    separation_relative_floor: float = pydantic.Field(1.0, ge=0, le=1, allow_inf_nan=False)
    history_s: float = pydantic.Field(300.0, gt=0, le=3600, allow_inf_nan=False)
    confirm_s: float = pydantic.Field(0.6, gt=0, le=60, allow_inf_nan=False)
    settling_s: float = pydantic.Field(1.0, gt=0, le=600, allow_inf_nan=False)
    gnss_consistency: bool = True
    gnss_consistency_window_s: float = pydantic.Field(2.0, gt=0, le=60, allow_inf_nan=False)
    gnss_consistency_false_alert_probability: float = pydantic.Field(1e-5, gt=0, lt=0.5, allow_inf_nan=False)
    gnss_ramp_test: bool = True
    gnss_ramp_window_s: float = pydantic.Field(6.0, ge=0.5, le=30, allow_inf_nan=False)
    gnss_ramp_threshold_h: float = pydantic.Field(GNSS_RAMP_THRESHOLDS[0], gt=0, le=1e4, allow_inf_nan=False)
    gnss_ramp_threshold_v: float = pydantic.Field(GNSS_RAMP_THRESHOLDS[1], gt=0, le=1e4, allow_inf_nan=False)
    rebuild_after_exclusion: bool = False
    latch_after_exclusion: bool = True


def load_integrity_options(source: str | Path | Mapping[str, Any]) -> IntegrityOptions:
    """Read :class:`IntegrityOptions` from a TOML file (its ``[integrity]`` table, or the whole
    file when it has none) or from the mapping of such a table; every key is optional.

    Raises:
        ConfigError: unreadable file, invalid TOML, unknown key or bad value (source and key named).
    """
    if isinstance(source, Mapping):
        label, table, prefix = "integrity options", dict(source), ""
    else:
        label, table = config.resolve("", source)
        prefix = ""
        if isinstance(table.get("integrity"), dict):
            table, prefix = table["integrity"], "integrity"
    s = config.validate(_Integrity, label, table, prefix)
    values = s.model_dump()
    values["monitored"] = tuple(values["monitored"])
    try:
        return IntegrityOptions(**values)
    except ValueError as exc:  # cross-field checks (user limits, duplicates)
        text = str(exc)
        key = text.split(" ", 1)[0]
        raise ConfigError(label, f"{prefix}.{key}" if prefix else key, text) from None


# --------------------------------------------------------------------------------------------
# the maths (pure functions, tested against hand computations)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Coefficients:
    """Multipliers of the tests and protection levels for ``n_sub`` sub-solutions (module doc).

    Attributes:
        k_fa: detection threshold in sigma of the separation (all axes).
        k_ff: fault-free multiplier per axis (lateral, longitudinal, vertical).
        k_md: missed-detection multiplier per axis.
    """

    k_fa: float
    k_ff: tuple[float, float, float]
    k_md: tuple[float, float, float]


def coefficients(n_sub: int, integrity_risk: float, false_alert_probability: float,
                 fault_probability: float) -> Coefficients:
    """``K_fa = Q^-1(P_FA / (2 * 3 * n))``, and per axis ``K_ff = Q^-1(I_q / (2 (n + 1)))``,
    ``K_md = Q^-1(min(1/2, I_q / (2 (n + 1) p)))`` with ``I_q`` = I/4, I/4, I/2."""
    n = max(int(n_sub), 1)
    k_fa = float(stats.norm.isf(false_alert_probability / (2 * 3 * n)))
    shares = (integrity_risk / 4, integrity_risk / 4, integrity_risk / 2)
    k_ff = tuple(float(stats.norm.isf(i / (2 * (n_sub + 1)))) for i in shares)
    k_md = tuple(float(stats.norm.isf(min(0.5, i / (2 * (n_sub + 1) * fault_probability))))
                 for i in shares)
    return Coefficients(k_fa, k_ff, k_md)  # type: ignore[arg-type]


def position_in_runway(est: StateEstimate | SmoothedState, R_NtoR: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(x_m, P_m2)``: body position on the axes (lateral X_R, longitudinal Z_R, height -Y_R)
    and its 3x3 covariance. The pose covariance is in the body tangent (translation block
    ``[3:, 3:]`` in B, ``p = p_hat + R_BtoN dt``), so ``P_N = R_BtoN P_t R_BtoN^T``."""
    R_BtoN = R_from_quat_wxyz(est.q_BtoN_wxyz)
    p_R = R_NtoR @ np.asarray(est.p_BinN_m, float)
    M = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]) @ R_NtoR @ R_BtoN
    P = M @ np.asarray(est.cov_pose, float)[3:, 3:] @ M.T
    return np.array([p_R[0], p_R[2], -p_R[1]]), P


@dataclass(frozen=True)
class Separation:
    """Solution-separation test of one sub-solution (per axis, m)."""

    dx_m: np.ndarray
    sigma_ss_m: np.ndarray
    sigma_sub_m: np.ndarray
    threshold_m: np.ndarray

    @property
    def ratio(self) -> float:
        """``max_q |dx_q| / T_q`` (> 1: detection)."""
        return float(np.max(np.abs(self.dx_m) / self.threshold_m))

    @property
    def statistic_sigma(self) -> float:
        return float(np.max(np.abs(self.dx_m) / self.sigma_ss_m))


def separation(x0_m: np.ndarray, P0_m2: np.ndarray, xj_m: np.ndarray, Pj_m2: np.ndarray,
               k_fa: float, floor_m: float, relative_floor: float = 0.0) -> Separation:
    """``dx = x_0 - x_j``, ``sigma_ss^2 = max(diag(P_j - P_0), floor^2, (rel sigma_j)^2)``,
    ``T = K_fa sigma_ss``."""
    var_j = np.maximum(np.diag(Pj_m2), 0.0)
    var = np.maximum(var_j - np.diag(P0_m2), relative_floor ** 2 * var_j)
    s_ss = np.sqrt(np.maximum(var, floor_m ** 2))
    return Separation(np.asarray(x0_m - xj_m, float), s_ss, np.sqrt(var_j), k_fa * s_ss)


def protection_levels(sigma0_m: np.ndarray, subs: list[Separation],
                      c: Coefficients) -> tuple[float, float, np.ndarray]:
    """``(HPL, VPL, PL per axis)``: ``PL_q = max(K_ff,q s_0,q, max_j (max(T_j,q, |dx_j,q|)
    + K_md,q s_j,q))``, ``HPL = hypot(PL_lat, PL_lon)``, ``VPL = PL_vert``.

    Under a fault of ``j`` the sub-solution ``j`` is fault-free and ``e_0 = e_j + dx_j``: while
    undetected ``|dx_j| <= T_j``; a separation above its threshold (detected, not excluded)
    enters with its measured size, so the PL still bounds the published error under every
    single-fault hypothesis."""
    pl = np.asarray(c.k_ff) * np.asarray(sigma0_m, float)
    for s in subs:
        pl = np.maximum(pl, np.maximum(s.threshold_m, np.abs(s.dx_m)) + np.asarray(c.k_md) * s.sigma_sub_m)
    return float(math.hypot(pl[0], pl[1])), float(pl[2]), pl


class InnovationWindow:
    """Sum of NIS over a sliding window of capture time, against the chi-square bound."""

    def __init__(self, window_s: float, tail: float) -> None:
        self.window_ns = int(round(window_s * NS))
        self.tail = tail
        self._items: deque[tuple[int, float, int]] = deque()
        self._bound: dict[int, float] = {}

    def add(self, t_ns: int, nis: float, dof: int) -> None:
        self._items.append((int(t_ns), float(nis), int(dof)))

    def ratio(self, now_ns: int) -> tuple[float, float, int]:
        """``(ratio, sum NIS, dof)`` over captures in ``[now - window, now]``; ratio 0 if empty."""
        cut = now_ns - self.window_ns
        items = [it for it in self._items if it[0] >= cut]
        self._items = deque(items)
        if not items:
            return 0.0, 0.0, 0
        q = sum(it[1] for it in items)
        n = sum(it[2] for it in items)
        bound = self._bound.get(n)
        if bound is None:
            bound = self._bound[n] = float(stats.chi2.isf(self.tail, n))
        return q / bound, q, n


def nis_of(status: AidStatus) -> float | None:
    """``nu^T S^-1 nu`` of an attempt that computed an innovation (fused or gated), else None."""
    nu = np.asarray(status.innovation, float)
    if nu.size == 0 or (not status.fused and status.reason != Reason.GATE.value):
        return None
    S = np.asarray(status.innovation_cov, float).reshape(nu.size, nu.size)
    try:
        v = float(nu @ np.linalg.solve(S, nu))
    except np.linalg.LinAlgError:
        return None
    return v if math.isfinite(v) else None


class GnssConsistency:
    """GNSS position against the receiver's own velocity over ``window_s`` (per fix).

    Over the fixes ``0..m`` of the window, the position not explained by the velocity::

        d_i = (p_i - p_0) - sum_{l<i} (t_l+1 - t_l) (v_l + v_l+1) / 2      (trapezoid; antenna, N)
        r = mean(d over the last n fixes) - mean(d over the first n fixes),  n = min(n_avg, m/2)
        Sigma_r = diag((sum_last s_w^2 + sum_first s_w^2) / n^2 + 2 s_b^2 (1 - exp(-T / tau))
                       + sum_l c_l^2 s_vel^2)
        ratio = r^T Sigma_r^-1 r / chi2_3^-1(1 - tail)

    ``s_w^2 = acc^2 - s_b^2`` is the white part of the reported accuracy and ``s_b``, ``tau`` the
    correlated receiver error of the fusion options (``gnss_bias_sigma_*``, ``gnss_bias_tau_s``;
    ``s_b = 0`` without ``gnss_bias``); ``c_l`` are the trapezoid weights of the velocities over
    the whole window (an upper bound of the velocity term). A position error that grows while the
    velocity stays right (the classical slow ramp) shows in ``r`` at its full size, which the
    filter's own innovation hides: the filter follows the ramp and its innovation covariance
    neglects the position / receiver-error cross-covariance.
    """

    def __init__(self, frame: Any, window_s: float, tail: float, sigma_b_m: np.ndarray,
                 tau_s: float, n_avg: int = 1, max_gap_s: float = 1.0) -> None:
        self.frame = frame
        self.window_ns = int(round(window_s * NS))
        self.max_gap_ns = int(round(max_gap_s * NS))
        self.bound = float(stats.chi2.isf(tail, 3))
        self.sigma_b_m = np.asarray(sigma_b_m, float)
        self.tau_s = float(tau_s)
        self.n_avg = int(n_avg)
        self._fixes: deque[tuple[int, np.ndarray, np.ndarray, np.ndarray, float]] = deque()
        #: (ratio, r (3,) m, window span s) of the last test
        self.last: tuple[float, np.ndarray, float] = (0.0, np.zeros(3), 0.0)

    def add(self, fix: GnssFix) -> float | None:
        """Ratio of the test ending at this fix (None: fix not usable, or no earlier fix)."""
        from datasets.records import GnssFixType

        acc = np.array([fix.h_acc_m, fix.h_acc_m, fix.v_acc_m], float)
        if (fix.fix_type < GnssFixType.FIX_3D or not np.all(np.isfinite(acc)) or not np.all(acc > 0)
                or not (math.isfinite(fix.vel_acc_mps) and fix.vel_acc_mps > 0)):
            return None
        t = int(fix.t_ns)
        if self._fixes and t <= self._fixes[-1][0]:
            return None  # out of order or repeated: not part of the chain
        if self._fixes and t - self._fixes[-1][0] > self.max_gap_ns:
            self._fixes.clear()
        p = np.asarray(self.frame.geodetic_to_ned(fix.lat_deg, fix.lon_deg, fix.height_m), float)
        v = np.asarray(fix.v_inN_mps, float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))) or np.linalg.norm(p) > 1e6:
            return None
        s_w2 = np.maximum(acc ** 2 - self.sigma_b_m ** 2, 0.05 ** 2)
        self._fixes.append((t, p, v, s_w2, float(fix.vel_acc_mps)))
        while len(self._fixes) > 2 and t - self._fixes[1][0] >= self.window_ns:
            self._fixes.popleft()
        if len(self._fixes) < 2:
            return None
        fx = list(self._fixes)
        dts = np.array([(b[0] - a[0]) / NS for a, b in zip(fx, fx[1:])])
        vs = np.array([f[2] for f in fx])
        integral = np.vstack([np.zeros(3), np.cumsum(dts[:, None] * (vs[:-1] + vs[1:]) / 2.0, axis=0)])
        d = np.array([f[1] for f in fx]) - fx[0][1] - integral
        n = max(1, min(self.n_avg, len(fx) // 2))
        r = d[-n:].mean(axis=0) - d[:n].mean(axis=0)
        c = np.zeros(len(fx))
        c[:-1] += dts / 2.0
        c[1:] += dts / 2.0
        span_s = float(np.sum(dts))
        white = (sum(f[3] for f in fx[-n:]) + sum(f[3] for f in fx[:n])) / n ** 2
        var = (white + 2.0 * self.sigma_b_m ** 2 * (1.0 - math.exp(-span_s / self.tau_s))
               + np.sum((c * np.array([f[4] for f in fx])) ** 2))
        ratio = float(np.sum(r ** 2 / var)) / self.bound
        self.last = (ratio, r, span_s)
        return ratio


class GnssRampTest:
    """Sequential test of a GNSS position ramp of unknown onset and slope (GLR), per fix.

    Over the fixes ``0..m`` of the last ``window_s`` the residual of the position against the
    receiver's own velocity (as :class:`GnssConsistency`, per axis of N)::

        d_i = (p_i - p_0) - sum_{l<i} (t_l+1 - t_l) (v_l + v_l+1) / 2
            = c + e_i - V_i                 (c = -e_0 free; e the position error, V the
                                             integrated velocity error)

    Noise model (the fusion options' receiver error, the fix's reported accuracies)::

        Cov(e_i, e_j) = s_b^2 exp(-|t_i - t_j| / tau) + s_w,i^2 delta_ij,  s_w^2 = acc^2 - s_b^2
        Cov(V) = C diag(s_vel^2) C^T       (C the trapezoid weights)

    A ramp of slope ``a`` from fix ``k`` adds ``a h_k``, ``h_k,i = max(t_i - t_k, 0)``. For every
    onset ``k`` the generalised least squares fit of ``[1, h_k]`` gives the slope and its
    statistic ``T_k = a_k^2 / var(a_k)`` (chi-square with 1 dof per axis under no fault). The
    horizontal statistic is ``max_k (T_N,k + T_E,k)`` (chi2_2: the direction is unknown), the
    vertical ``max_k T_D,k``; each against its own threshold (``thresholds``). Unlike the
    end-point test it uses every fix after the onset and the offset the fixes before it pin
    down; its power against a ramp is limited by the receiver's correlated error, whose
    increments (variance ``2 s_b^2 dt / tau``) look like a ramp over short times.
    """

    def __init__(self, frame: Any, window_s: float, sigma_b_m: np.ndarray, tau_s: float,
                 thresholds: tuple[float, float], max_gap_s: float = 1.0,
                 min_onset_age_s: float = 0.0) -> None:
        self.frame = frame
        self.window_ns = int(round(window_s * NS))
        self.max_gap_ns = int(round(max_gap_s * NS))
        self.sigma_b_m = np.asarray(sigma_b_m, float)
        self.tau_s = float(tau_s)
        self.thresholds = (float(thresholds[0]), float(thresholds[1]))
        self.min_onset_age_s = float(min_onset_age_s)
        self._fixes: deque[tuple[int, np.ndarray, np.ndarray, np.ndarray, float]] = deque()
        #: (horizontal statistic, vertical statistic, slope N (3,) m/s of the best onset,
        #:  onset age s) of the last test
        self.last: tuple[float, float, np.ndarray, float] = (0.0, 0.0, np.zeros(3), 0.0)

    def add_fix(self, fix: GnssFix) -> tuple[float, float] | None:
        """``(horizontal, vertical)`` statistic / threshold ratios of the test ending at this fix
        (None: fix not usable, or fewer than three fixes in the window)."""
        from datasets.records import GnssFixType

        acc = np.array([fix.h_acc_m, fix.h_acc_m, fix.v_acc_m], float)
        if (fix.fix_type < GnssFixType.FIX_3D or not np.all(np.isfinite(acc)) or not np.all(acc > 0)
                or not (math.isfinite(fix.vel_acc_mps) and fix.vel_acc_mps > 0)):
            return None
        p = np.asarray(self.frame.geodetic_to_ned(fix.lat_deg, fix.lon_deg, fix.height_m), float)
        v = np.asarray(fix.v_inN_mps, float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))) or np.linalg.norm(p) > 1e6:
            return None
        return self.add(int(fix.t_ns), p, v, acc, float(fix.vel_acc_mps))

    def add(self, t_ns: int, p_m: np.ndarray, v_mps: np.ndarray, acc_m: np.ndarray,
            vel_acc_mps: float) -> tuple[float, float] | None:
        """As :meth:`add_fix` from the fix's position and velocity (N, m and m/s) and its
        reported 1-sigma accuracies per axis."""
        t = int(t_ns)
        if self._fixes and t <= self._fixes[-1][0]:
            return None
        if self._fixes and t - self._fixes[-1][0] > self.max_gap_ns:
            self._fixes.clear()
        s_w2 = np.maximum(np.asarray(acc_m, float) ** 2 - self.sigma_b_m ** 2, 0.05 ** 2)
        self._fixes.append((t, np.asarray(p_m, float), np.asarray(v_mps, float), s_w2, vel_acc_mps))
        while len(self._fixes) > 3 and t - self._fixes[1][0] >= self.window_ns:
            self._fixes.popleft()
        if len(self._fixes) < 3:
            return None
        stat_h, stat_v, slope, age = ramp_glr(list(self._fixes), self.sigma_b_m, self.tau_s,
                                             self.min_onset_age_s)
        self.last = (stat_h, stat_v, slope, age)
        return stat_h / self.thresholds[0], stat_v / self.thresholds[1]


def ramp_glr(fixes: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, float]],
             sigma_b_m: np.ndarray, tau_s: float,
             min_onset_age_s: float = 0.0) -> tuple[float, float, np.ndarray, float]:
    """The GLR statistics of :class:`GnssRampTest` over ``fixes`` ``(t_ns, p (3,), v (3,),
    s_w^2 (3,), s_vel)``: ``(horizontal, vertical, slope of the best onset (3,) m/s, its age s)``.
    Onsets at fixes ``0..m-1`` (at least ``min_onset_age_s`` before the last fix)."""
    t = np.array([f[0] for f in fixes], float) / NS
    t = t - t[0]
    m = len(fixes)
    dts = np.diff(t)
    vs = np.array([f[2] for f in fixes])
    integral = np.vstack([np.zeros(3), np.cumsum(dts[:, None] * (vs[:-1] + vs[1:]) / 2.0, axis=0)])
    d = np.array([f[1] for f in fixes]) - fixes[0][1] - integral
    # trapezoid weights: V_i = sum_l C[i, l] u_l
    C = np.zeros((m, m))
    for i in range(1, m):
        C[i, :i] += dts[:i] / 2.0
        C[i, 1:i + 1] += dts[:i] / 2.0
    s_vel = np.array([f[4] for f in fixes])
    CV = (C * s_vel[None, :]) @ (C * s_vel[None, :]).T
    corr = np.exp(-np.abs(t[:, None] - t[None, :]) / tau_s)
    sw2 = np.array([f[3] for f in fixes])
    onsets = [k for k in range(m - 1) if t[-1] - t[k] >= min_onset_age_s - 1e-9]
    if not onsets:
        return 0.0, 0.0, np.zeros(3), 0.0
    H = np.maximum(t[:, None] - t[None, onsets], 0.0)  # (m, K)
    T = np.zeros((3, len(onsets)))
    A = np.zeros((3, len(onsets)))
    for ax in range(3):
        S = sigma_b_m[ax] ** 2 * corr + np.diag(sw2[:, ax]) + CV
        L = np.linalg.cholesky(S)
        Z = np.linalg.solve(L, np.column_stack([np.ones(m), d[:, ax], H]))
        u = Z[:, 0] / np.linalg.norm(Z[:, 0])
        y = Z[:, 1] - u * (u @ Z[:, 1])
        Hh = Z[:, 2:] - np.outer(u, u @ Z[:, 2:])
        hh = np.einsum("ik,ik->k", Hh, Hh)
        hy = Hh.T @ y
        T[ax] = hy ** 2 / hh
        A[ax] = hy / hh
    th = T[0] + T[1]
    kh, kv = int(np.argmax(th)), int(np.argmax(T[2]))
    stat_h, stat_v = float(th[kh]), float(T[2, kv])
    k = kh if stat_h >= stat_v else kv
    slope = A[:, k].copy()
    return stat_h, stat_v, slope, float(t[-1] - t[onsets[k]])


# --------------------------------------------------------------------------------------------
# the bank of solutions
# --------------------------------------------------------------------------------------------
def _owner(record: Any) -> str | None:
    for sensor, kinds in SENSOR_RECORDS.items():
        if isinstance(record, kinds):
            return sensor
    return None


def solution_name(excluded: frozenset[str] | set[str]) -> str:
    return "all" if not excluded else "".join(f"-{s}" for s in sorted(excluded))


class _Solution:
    """One filter of the bank and what the monitor tracks of it."""

    def __init__(self, excluded: frozenset[str], filt: Any, options: IntegrityOptions) -> None:
        self.excluded = excluded
        self.filt = filt
        self.last: StateEstimate | None = None
        self.first_t_ns: int | None = None  # time of its first current-state estimate
        self.windows = {s: InnovationWindow(options.innovation_window_s,
                                            options.innovation_false_alert_probability)
                        for s in SENSOR_AIDS}
        self.cpu_s = 0.0

    @property
    def name(self) -> str:
        return solution_name(self.excluded)

    @property
    def initialised(self) -> bool:
        return bool(self.filt.initialised)

    def accepts(self, record: Any, owner: str | None) -> bool:
        return owner is None or owner not in self.excluded or not self.initialised

    def push(self, record: Any) -> list[Any]:
        t0 = time.process_time()
        outs = self.filt.push(record)
        self.cpu_s += time.process_time() - t0
        self.observe(outs)
        return outs

    def observe(self, outs: list[Any]) -> None:
        for o in outs:
            if isinstance(o, StateEstimate):
                self.last = o
                if self.first_t_ns is None:
                    self.first_t_ns = o.t_ns
            elif isinstance(o, AidStatus):
                owner = _AID_OWNER.get(o.sensor)
                if owner is not None:
                    nis = nis_of(o)
                    if nis is not None:
                        self.windows[owner].add(o.t_ns, nis, np.asarray(o.innovation).size)

    def ratios(self, now_ns: int) -> dict[str, tuple[float, float, int]]:
        return {s: w.ratio(now_ns) for s, w in self.windows.items()}


class IntegrityMonitor:
    """Solution-separation integrity monitor with fault detection and exclusion (module doc).

    Args:
        fusion_options: :class:`FusionOptions` of every solution (``covariance_period_s`` lowered
            to the integrity options'; sub-solutions also get ``sub_node_spacing_s`` and no
            smoothed-node covariances, which are not published).
        integrity_options: :class:`IntegrityOptions`.
        runway, metadata, cameras: as :class:`fusion.filter.NavigationFilter`.
    """

    def __init__(self, fusion_options: FusionOptions, integrity_options: IntegrityOptions, runway: Any,
                 metadata: Mapping[str, str] | None = None, cameras: Mapping[str, Any] | None = None) -> None:
        self.options = integrity_options
        o = integrity_options
        self.fusion_options = replace(fusion_options, covariance_period_s=min(
            fusion_options.covariance_period_s, o.covariance_period_s))
        sub = replace(self.fusion_options, smoothed_covariance_period_s=0.0)
        if o.sub_node_spacing_s is not None:
            sub = replace(sub, node_spacing_s=o.sub_node_spacing_s)
        self.sub_fusion_options = sub
        self.runway = runway
        self.metadata = dict(metadata or {})
        self.cameras = dict(cameras or {})
        self.R_NtoR = np.asarray(runway.frame.R_NtoR, float)
        self.hal_m, self.val_m = o.limits_m
        self.excluded: list[str] = []
        self.published = _Solution(frozenset(), self._make(frozenset(), main=True), o)
        self.subs: dict[str, _Solution] = {
            s: _Solution(frozenset({s}), self._make(frozenset({s})), o) for s in o.monitored}
        #: per sensor ``{"fused": n, "rejected": {reason: n}}`` of the published stream
        self.counts: dict[str, dict[str, Any]] = {}
        #: process CPU time per solution name, s (solutions dropped at an exclusion included)
        self.cpu_s: dict[str, float] = {}
        self.statuses = 0
        self._history: deque[Any] = deque()
        self._next_status_ns: int | None = None
        self._armed = False
        self._alert = False
        self._fault: dict[str, Any] | None = None  # the detected, not excluded fault
        self._latched: str = ""  # reason of an alert held for the rest of the run
        self._inconsistent: set[str] = set()
        self._since: dict[str, int] = {}  # sensor -> first epoch of its current evidence > 1
        self._coeff_cache: dict[int, Coefficients] = {}
        fo = self.fusion_options
        self._gnss_check = GnssConsistency(
            runway.frame, o.gnss_consistency_window_s, o.gnss_consistency_false_alert_probability,
            fo.gnss_bias_sigma_m if fo.gnss_bias else np.zeros(3), fo.gnss_bias_tau_s)
        self._gnss_ratio: tuple[float, int] = (0.0, 0)  # (ratio, arrival time of its fix)
        self._ramp_test = GnssRampTest(
            runway.frame, o.gnss_ramp_window_s,
            fo.gnss_bias_sigma_m if fo.gnss_bias else np.zeros(3), fo.gnss_bias_tau_s,
            (o.gnss_ramp_threshold_h, o.gnss_ramp_threshold_v))
        self._ramp_ratio: tuple[float, int] = (0.0, 0)  # (max(h, v) ratio, arrival of its fix)

    # -- construction --------------------------------------------------------------------------
    def _make(self, excluded: frozenset[str], main: bool = False) -> Any:
        if main or self.options.sub_estimator == "graph":
            from fusion.filter import NavigationFilter
            opts = self.fusion_options if main else self.sub_fusion_options
            return NavigationFilter(opts, self.runway, self.metadata, self.cameras)
        from fusion.ekf import EkfFilter, EkfOptions
        return EkfFilter(EkfOptions(fusion=self.fusion_options), self.runway, self.metadata, self.cameras)

    def _coefficients(self, n_sub: int) -> Coefficients:
        c = self._coeff_cache.get(n_sub)
        if c is None:
            o = self.options
            c = self._coeff_cache[n_sub] = coefficients(n_sub, o.integrity_risk,
                                                        o.false_alert_probability, o.fault_probability)
        return c

    @property
    def update_ms(self) -> list[float]:
        return list(getattr(self.published.filt, "update_ms", []))

    @property
    def output_ms(self) -> list[float]:
        return list(getattr(self.published.filt, "output_ms", []))

    @property
    def solutions(self) -> list[_Solution]:
        return [self.published, *self.subs.values()]

    # -- public API ------------------------------------------------------------------------------
    def push(self, record: Any) -> list[Any]:
        """Feed one record (arrival order); the published solution's outputs plus integrity."""
        owner = _owner(record)
        out: list[Any] = []
        if isinstance(record, Record) and self.options.rebuild_after_exclusion:
            self._remember(record)
        if (isinstance(record, GnssFix) and self.options.gnss_consistency
                and "gnss" not in self.excluded):
            ratio = self._gnss_check.add(record)
            if ratio is not None:
                self._gnss_ratio = (ratio, int(record.arrival_t_ns))
        if (isinstance(record, GnssFix) and self.options.gnss_ramp_test
                and "gnss" not in self.excluded):
            hv = self._ramp_test.add_fix(record)
            if hv is not None:
                self._ramp_ratio = (max(hv), int(record.arrival_t_ns))
        pub = self.published
        if pub.accepts(record, owner):
            out.extend(self._published_outputs(pub.push(record)))
        else:
            out.extend(self._withheld(record, owner))
        for s in self.subs.values():
            if s.accepts(record, owner):
                self._sub_outputs(s, s.push(record), out)
        if owner in ("ils", "gnss") and owner in self.subs:
            self._own_test_checked(owner, record, out)
        if isinstance(record, ImuSample):
            t = int(record.t_ns)
            if self._next_status_ns is None:
                self._next_status_ns = t
            if t >= self._next_status_ns:
                period = int(round(self.options.status_period_s * NS))
                self._next_status_ns = (t // period + 1) * period
                self._epoch(t, out)
        return out

    def _own_test_checked(self, sensor: str, record: Any, out: list[Any]) -> None:
        """The published filter's own test of ``sensor`` rejects it: the ILS beam checks (stuck
        value, windowed consistency: ``fusion.factors.ils.IlsBeamMonitor``) a beam, or the GNSS
        receiver's consistency test (``fusion.factors.gnss.GnssReceiverMonitor``) the receiver.
        That is the sensor's own test failing, so it is excluded from the whole bank at once.
        Left to the separation tests instead, the sub-solutions that still fuse the faulty
        sensor separate from the published one that rejects it: measured on a 0.02 DDM
        glideslope bias, 6 s of HPL alert and a separation-only GNSS detection, with the ILS
        never excluded; and the published filter's rejected GNSS attempts (``inconsistent``)
        are no evidence for its innovation test (:func:`nis_of`)."""
        attr, what = {
            "ils": ("ils_rejected_beams", "ILS beam checks reject"),
            "gnss": ("gnss_rejected_axes", "GNSS consistency test rejects the receiver on"),
        }[sensor]
        parts = getattr(self.published.filt, attr, frozenset())
        if not parts:
            return
        t = int(getattr(record, "arrival_t_ns", record.t_ns))
        key = "beams" if sensor == "ils" else "axes"
        out.append(self._event(t, "fault_detected", sensor,
                               f"the published filter's {what} {', '.join(sorted(parts))}",
                               {key: sorted(parts)}))
        self._exclude(sensor, t, {sensor: 1.0}, {}, None, out)

    def finish(self) -> list[Any]:
        """End of data: the published solution's tail (sub-solutions' tails are dropped)."""
        out = self._published_outputs(self.published.filt.finish())
        for s in self.subs.values():
            s.filt.finish()
        for s in self.solutions:
            self.cpu_s[s.name] = self.cpu_s.get(s.name, 0.0) + s.cpu_s
            s.cpu_s = 0.0
        return out

    # -- streams -----------------------------------------------------------------------------------
    def _remember(self, record: Record) -> None:
        h = self._history
        h.append(record)
        now = int(getattr(record, "arrival_t_ns", record.t_ns))
        cut = now - int(self.options.history_s * NS)
        while h and int(getattr(h[0], "arrival_t_ns", h[0].t_ns)) < cut:
            h.popleft()

    def _count(self, sensor: str, fused: bool, reason: str) -> None:
        c = self.counts.setdefault(sensor, {"fused": 0, "rejected": Counter()})
        if fused:
            c["fused"] += 1
        else:
            c["rejected"][reason] += 1

    def _published_outputs(self, outs: list[Any]) -> list[Any]:
        for o in outs:
            if isinstance(o, AidStatus):
                self._count(o.sensor, o.fused, o.reason)
        return outs

    def _withheld(self, record: Any, owner: str | None) -> list[Any]:
        """AidStatus of a record of an excluded sensor (counted, never fused)."""
        if owner is None or isinstance(record, (CameraExposure, CameraFrame)):
            return []
        t = int(record.t_ns)
        arrival = int(getattr(record, "arrival_t_ns", t))
        out = []
        for aid in SENSOR_AIDS[owner]:
            out.append(AidStatus(aid, t, arrival, np.zeros(0), np.zeros((0, 0)), float("nan"), False,
                                 EXCLUDED_REASON, f"{owner} excluded by the integrity monitor"))
            self._count(aid, False, EXCLUDED_REASON)
        return out

    def _sub_outputs(self, s: _Solution, outs: list[Any], out: list[Any]) -> None:
        for o in outs:
            if isinstance(o, FilterEvent) and o.kind in ("smoother_reset", "initialised"):
                kind = "sub_solution_reset" if o.kind == "smoother_reset" else "sub_solution_initialised"
                sensor = next(iter(s.excluded - set(self.excluded)), "")
                out.append(self._event(o.t_ns, kind, sensor, f"{s.name}: {o.message}", {}))

    def _event(self, t_ns: int, kind: str, sensor: str, reason: str, values: dict[str, Any]) -> IntegrityEvent:
        log.info("integrity %s %s at t=%d ns: %s", kind, sensor, t_ns, reason)
        return IntegrityEvent(int(t_ns), kind, sensor, reason, values)

    # -- decision epoch ---------------------------------------------------------------------------
    def _settled(self, t_ns: int) -> bool:
        """Every solution has estimated for ``settling_s`` (initial transients and the first
        covariance refreshes are over)."""
        need = int(round(self.options.settling_s * NS))
        return all(s.first_t_ns is not None and t_ns - s.first_t_ns >= need for s in self.solutions)

    def _epoch(self, t_ns: int, out: list[Any]) -> None:
        o = self.options
        ratios_pub = self._ratios(t_ns)
        seps = self._separations()
        if not self._settled(t_ns):
            out.append(self._status(t_ns, seps, ratios_pub, out, settled=False))
            return
        self._innovation_events(t_ns, ratios_pub, out)
        evidence = self._evidence(t_ns, seps, ratios_pub)
        confirm_ns = int(round(o.confirm_s * NS))
        detected = {}
        for j, e in evidence.items():
            if e <= 1.0:
                self._since.pop(j, None)
                continue
            first = self._since.setdefault(j, t_ns)
            if ratios_pub.get(j, (0.0,))[0] > 1.0 or t_ns - first >= confirm_ns:
                detected[j] = e
        if detected:
            self._on_detection(t_ns, detected, seps, ratios_pub, out)
            if self._fault is not None:
                self._fault["direct"] = any(r[0] > 1.0 for r in ratios_pub.values())
            if o.exclusion and self._fault is not None:
                self._try_exclusion(t_ns, evidence, seps, ratios_pub, out)
                if self._fault is None:  # excluded: the new bank's separations
                    seps = self._separations()
                    ratios_pub = self._ratios(t_ns)
            if (self._fault is not None and self.excluded and not self._latched
                    and o.latch_after_exclusion):
                self._latched = (f"fault of {self._fault['sensor']} detected after excluding "
                                 f"{', '.join(self.excluded)} (held for the rest of the run)")
                out.append(self._event(t_ns, "alert_latched", self._fault["sensor"], self._latched,
                                       {"excluded": list(self.excluded),
                                        "evidence": dict(detected)}))
        elif self._fault is not None and not any(e > 1.0 for e in evidence.values()):
            out.append(self._event(t_ns, "fault_cleared", self._fault["sensor"],
                                   "every separation and innovation test passes again",
                                   {"evidence": dict(evidence)}))
            self._fault = None
        out.append(self._status(t_ns, seps, ratios_pub, out))

    def _ratios(self, t_ns: int) -> dict[str, tuple[float, float, int]]:
        """Innovation-test ratios of the published solution per sensor, with the GNSS
        consistency test and the ramp GLR folded into ``gnss`` (their last fix, if it arrived
        within a second; ``n`` -1 / -2 marks them)."""
        r = self.published.ratios(t_ns)
        ratio, arrival = self._gnss_ratio
        if "gnss" not in self.excluded and t_ns - arrival <= NS and ratio > r["gnss"][0]:
            _, res_m, span = self._gnss_check.last
            r["gnss"] = (ratio, float(np.linalg.norm(res_m)), -1)  # -1: this test, not NIS
        ratio, arrival = self._ramp_ratio
        if "gnss" not in self.excluded and t_ns - arrival <= NS and ratio > r["gnss"][0]:
            _, _, slope, _ = self._ramp_test.last
            r["gnss"] = (ratio, float(np.linalg.norm(slope)), -2)  # -2: the ramp GLR
        return r

    def _gnss_internal(self, t_ns: int) -> float:
        """Largest ratio of the GNSS-only tests (position-velocity consistency, ramp GLR) of a
        fix that arrived within a second (0 after a GNSS exclusion)."""
        if "gnss" in self.excluded:
            return 0.0
        return max((r for r, arrival in (self._gnss_ratio, self._ramp_ratio)
                    if t_ns - arrival <= NS), default=0.0)

    def _evidence(self, t_ns: int, seps: dict[str, Separation],
                  ratios_pub: dict[str, tuple[float, float, int]]) -> dict[str, float]:
        """Per sensor not excluded: ``max(separation ratio, published innovation ratio)``
        (a sensor without a sub-solution has only its innovation ratio)."""
        ev = {j: max(seps[j].ratio if j in seps else 0.0, ratios_pub[j][0]) for j in self.subs}
        for s in SENSOR_AIDS:
            if s not in ev and s not in self.excluded:
                ev[s] = ratios_pub[s][0]
        return ev

    def _separations(self) -> dict[str, Separation]:
        pub = self.published.last
        if pub is None:
            return {}
        c = self._coefficients(len(self.subs))
        x0, P0 = position_in_runway(pub, self.R_NtoR)
        res = {}
        for j, s in self.subs.items():
            est = s.last
            if est is None or est.t_ns != pub.t_ns:
                continue
            xj, Pj = position_in_runway(est, self.R_NtoR)
            if not (np.all(np.isfinite(Pj)) and np.all(np.isfinite(P0))):
                continue
            res[j] = separation(x0, P0, xj, Pj, c.k_fa, self.options.separation_sigma_floor_m,
                                self.options.separation_relative_floor)
        return res

    def _innovation_events(self, t_ns: int, ratios: dict[str, tuple[float, float, int]], out: list[Any]) -> None:
        for s, (r, q, n) in ratios.items():
            bad = r > 1.0
            if bad and s not in self._inconsistent:
                self._inconsistent.add(s)
                if n == -2:  # the GNSS ramp GLR (see _ratios)
                    sh, sv, slope, age = self._ramp_test.last
                    th = self._ramp_test.thresholds
                    out.append(self._event(
                        t_ns, "innovation_inconsistent", s,
                        f"GNSS position leaves its velocity at {np.linalg.norm(slope):.2f} m/s "
                        f"since {age:.1f} s (ramp GLR horizontal {sh:.1f} / {th[0]:g}, vertical "
                        f"{sv:.1f} / {th[1]:g})",
                        {"test": "gnss_ramp_glr", "slope_inN_mps": slope.tolist(), "onset_age_s": age,
                         "statistic_h": sh, "statistic_v": sv, "threshold_h": th[0],
                         "threshold_v": th[1], "ratio": r}))
                    continue
                if n < 0:  # the GNSS position-velocity consistency test (see _ratios)
                    ratio, res_m, span = self._gnss_check.last
                    out.append(self._event(
                        t_ns, "innovation_inconsistent", s,
                        f"GNSS position moved {q:.2f} m more than its velocity explains over "
                        f"{span:.1f} s (ratio {r:.2f})",
                        {"test": "gnss_consistency", "residual_inN_m": res_m.tolist(),
                         "span_s": span, "ratio": r}))
                    continue
                out.append(self._event(t_ns, "innovation_inconsistent", s,
                                       f"{self.published.name}: windowed NIS {q:.1f} over {n} dof "
                                       f"above its chi-square bound (ratio {r:.2f})",
                                       {"test": "nis_window", "nis_sum": q, "dof": n, "ratio": r,
                                        "window_s": self.options.innovation_window_s}))
            elif not bad and s in self._inconsistent:
                self._inconsistent.discard(s)
                out.append(self._event(t_ns, "innovation_consistent", s,
                                       f"{self.published.name}: windowed NIS within its bound",
                                       {"nis_sum": q, "dof": n, "ratio": r}))

    def _on_detection(self, t_ns: int, detected: dict[str, float], seps: dict[str, Separation],
                      ratios: dict[str, tuple[float, float, int]], out: list[Any]) -> None:
        if self._fault is not None:
            return
        worst = max(detected, key=detected.get)  # type: ignore[arg-type]
        sep = seps.get(worst)
        values: dict[str, Any] = {"evidence": dict(detected), "innovation_ratio": ratios[worst][0]}
        if sep is not None:
            values.update(separation_m=sep.dx_m.tolist(), threshold_m=sep.threshold_m.tolist(),
                          separation_ratio=sep.ratio)
        how = (f"separation {sep.ratio:.2f} x threshold" if sep is not None and sep.ratio > 1 else
               f"{({-1: 'consistency', -2: 'ramp GLR'}).get(ratios[worst][2], 'innovation')} test ratio "
               f"{ratios[worst][0]:.2f}")
        self._fault = {"sensor": worst, "t_ns": t_ns}
        out.append(self._event(t_ns, "fault_detected", worst,
                               f"{self.published.name}: {how} (largest evidence of "
                               f"{', '.join(sorted(detected))})", values))

    def _try_exclusion(self, t_ns: int, evidence: dict[str, float], seps: dict[str, Separation],
                       ratios_pub: dict[str, tuple[float, float, int]], out: list[Any]) -> None:
        candidates: dict[str, float] = {}
        refused: dict[str, str] = {}
        for j, s in self.subs.items():
            if not s.initialised or s.last is None:
                refused[j] = "sub-solution not initialised"
                continue
            r = {k: v[0] for k, v in s.ratios(t_ns).items()}
            worst = max(r.values(), default=0.0)
            if worst > 1.0:
                refused[j] = f"sub-solution inconsistent ({max(r, key=r.get)} ratio {worst:.2f})"
                continue
            candidates[j] = evidence.get(j, 0.0)
        plausible = [j for j, e in candidates.items() if e > 1.0]
        if len(plausible) > 1 and "gnss" in plausible and self._gnss_internal(t_ns) > 1.0:
            # a test of the GNSS fixes against themselves (position against the receiver's
            # velocity) failed: no other sensor's fault can set it off, so under one fault at a
            # time it is the GNSS, and another candidate's separation is its consequence (or a
            # sub-solution reset); an innovation failure of another sensor would be too
            plausible = ["gnss"]
        why = ""
        if not plausible:
            why = "no consistent sub-solution explains the fault yet"
        elif len(plausible) > 1:
            # two self-consistent explanations (e.g. GNSS and ILS disagree and nothing else
            # observes the axis): excluding either could publish the faulty one
            why = f"ambiguous: the sub-solutions without {' and without '.join(sorted(plausible))} are both consistent"
        elif ratios_pub.get(plausible[0], (0.0,))[0] <= 1.0:
            # separation only: sub-solution j differs from the published one, but that is also
            # what a fault of a sensor the sub-solution leans on without j looks like (the
            # published one hides it behind j): no test of j itself failed
            why = (f"separation only: no innovation test of {plausible[0]} failed, the sub-solution "
                   f"without it may be the faulty one")
        if why:
            if self._fault is not None and self._fault.get("refused") != why:
                self._fault["refused"] = why
                out.append(self._event(t_ns, "exclusion_failed", self._fault["sensor"], why,
                                       {"refused": refused, "candidates": candidates}))
            return
        k = plausible[0]
        self._exclude(k, t_ns, candidates, refused, seps.get(k), out)

    def _exclude(self, k: str, t_ns: int, candidates: dict[str, float], refused: dict[str, str],
                 sep: Separation | None, out: list[Any]) -> None:
        old = self.published
        new_pub = self.subs.pop(k)
        for s in (old, *self.subs.values()):  # dropped: they fused the faulty sensor
            self.cpu_s[s.name] = self.cpu_s.get(s.name, 0.0) + s.cpu_s
        self.excluded.append(k)
        self.published = new_pub
        values: dict[str, Any] = {"candidates": candidates, "refused": refused,
                                  "detected_t_ns": self._fault["t_ns"] if self._fault else t_ns}
        if sep is not None:
            values.update(separation_m=sep.dx_m.tolist(), threshold_m=sep.threshold_m.tolist())
        out.append(self._event(t_ns, "sensor_excluded", k,
                               f"published solution switched from {old.name} to {new_pub.name}; "
                               f"{k} excluded for the rest of the run", values))
        self._fault = None
        self._inconsistent.clear()
        self._since.clear()
        ex = frozenset(self.excluded)
        self.subs = {}
        records = list(self._history)
        if not self.options.rebuild_after_exclusion:
            self._since.clear()
            return
        for j in self.options.monitored:
            if j in ex:
                continue
            t0 = time.process_time()
            s = _Solution(ex | {j}, self._make(ex | {j}), self.options)
            for r in records:
                if s.accepts(r, _owner(r)):
                    s.observe(s.filt.push(r))
            s.cpu_s = time.process_time() - t0
            self.subs[j] = s
            span_s = ((int(getattr(records[-1], "arrival_t_ns", records[-1].t_ns))
                       - int(getattr(records[0], "arrival_t_ns", records[0].t_ns))) / NS
                      if records else 0.0)
            out.append(self._event(t_ns, "sub_solution_reset", j,
                                   f"{s.name} rebuilt from {len(records)} records ({span_s:.1f} s)",
                                   {"records": len(records), "span_s": span_s, "cpu_s": s.cpu_s,
                                    "initialised": s.initialised}))

    def _status(self, t_ns: int, seps: dict[str, Separation],
                ratios: dict[str, tuple[float, float, int]], out: list[Any],
                settled: bool = True) -> IntegrityStatus:
        pub = self.published.last
        c = self._coefficients(len(self.subs))
        hpl = vpl = float("nan")
        sigma0 = [float("nan")] * 3
        if pub is not None and pub.t_ns == t_ns:
            _, P0 = position_in_runway(pub, self.R_NtoR)
            if np.all(np.isfinite(P0)):
                sigma0 = np.sqrt(np.maximum(np.diag(P0), 0.0)).tolist()
                if len(seps) == len(self.subs):  # every hypothesis monitored
                    hpl, vpl, _ = protection_levels(np.asarray(sigma0), list(seps.values()), c)
        computable = settled and math.isfinite(hpl) and math.isfinite(vpl)
        available = computable and hpl <= self.hal_m and vpl <= self.val_m
        if available and not self._armed:
            self._armed = True
            out.append(self._event(t_ns, "available", "", f"HPL {hpl:.2f} m, VPL {vpl:.2f} m within "
                                   f"{self.hal_m:g} / {self.val_m:g} m",
                                   {"hpl_m": hpl, "vpl_m": vpl}))
        reason = ""
        if self._armed:
            if not computable:
                reason = "protection levels not computable (a solution has no estimate)"
            elif hpl > self.hal_m:
                reason = f"HPL {hpl:.2f} m above HAL {self.hal_m:g} m"
            elif vpl > self.val_m:
                reason = f"VPL {vpl:.2f} m above VAL {self.val_m:g} m"
            elif self._fault is not None and (self._fault.get("direct", True) or self.excluded
                                              or len(seps) < len(self.options.monitored)):
                # a failed innovation test: the published solution fuses a measurement the
                # PLs' hypotheses do not bound (a separation-only detection with every
                # sub-solution in the bank is bounded: the PLs take the measured separation)
                reason = f"fault of {self._fault['sensor']} detected, not excluded"
            elif self._latched:
                reason = self._latched
        alert = bool(reason)
        if alert != self._alert:
            self._alert = alert
            out.append(self._event(t_ns, "alert" if alert else "alert_cleared",
                                   self._fault["sensor"] if self._fault else "",
                                   reason or "protection levels within the limits, no fault",
                                   {"hpl_m": hpl, "vpl_m": vpl, "hal_m": self.hal_m, "val_m": self.val_m}))
        self.statuses += 1
        return IntegrityStatus(
            t_ns, hpl, vpl, self.hal_m, self.val_m, available, alert, tuple(self.excluded),
            self.published.name,
            {j: s.statistic_sigma for j, s in seps.items()},
            {j: c.k_fa for j in seps},
            {j: s.dx_m.tolist() for j, s in seps.items()},
            {j: s.threshold_m.tolist() for j, s in seps.items()},
            {s: r[0] for s, r in ratios.items()},
            list(sigma0))

    def cost_summary(self) -> dict[str, float]:
        """Process CPU time per solution so far (dropped ones included), s."""
        out = dict(self.cpu_s)
        for s in self.solutions:
            out[s.name] = out.get(s.name, 0.0) + s.cpu_s
        return out
