"""IMU-fault monitoring: checks on the raw samples and on what the aids say about the propagation.

The IMU is the one sensor every estimate shares: a gyro that reports a plausible but wrong rate
bends every predicted state, and the aids (GNSS, vision, baro, ILS) are then gated out one after
the other, each "inconsistent with the estimate". Input validation cannot see it (the values are
inside the absurd bounds of :mod:`fusion.timeline`). Three kinds of checks can:

**Direct checks on the samples** (:class:`ImuMonitor`, per sensor: gyro, accelerometer):

* *stuck*: ``stuck_samples`` consecutive vectors bit-identical (all three axes). A working
  sensor always has noise (and a flying aircraft motion): float samples never repeat exactly.
  Off for a noiseless simulation (metadata ``noise = false``), whose samples may repeat;
* *saturated*: any axis at or beyond ``saturation_fraction`` of the sensor's range
  (``gyro_range_radps``, ``accel_range_mps2``) for ``saturation_samples`` samples in a row;
* *implausible*: ``|omega|`` above ``max_rate_radps`` or ``|f|`` above
  ``max_specific_force_mps2`` held longer than ``implausible_hold_s`` (no manoeuvre of the
  aircraft class holds such a rate or load that long).

A sensor declared faulty stays faulty until its samples pass every check for ``recovery_s``.
While it is faulty its samples are **bridged** (:meth:`ImuMonitor.bridge`): the gyro by a
zero-rate model, the accelerometer by the mean specific force of the last healthy second
(constant-force model), and the caller inflates the IMU noise densities to ``bridge_*`` so the
covariance says what the bridge is worth.

**Consequence check** (:class:`AidRejectionMonitor`): the independent aid groups (GNSS
position and velocity, vision, baro, ILS localizer and glide slope) are rejected at the
innovation gate *persistently and together*: over the last ``window_s`` at least
``min_groups`` groups each had ``min_attempts`` gated attempts of which at least
``reject_fraction`` were rejected. Independent sensors do not fail together; what they share is
the propagated state, i.e. the IMU (or a diverged estimate). The aids agreeing with one another
against the propagation is what allows re-initialising from them. Vision, which measures the
whole pose, vetoes a trip while it fuses (:data:`VISION_VETO`): a propagation wrong enough to
gate out two aids would gate out the camera's pose too, so two aids rejected while it fuses
are a fault of those aids.

**Rate check against vision** (:class:`GyroVisionCheck`): a plausible gyro offset passes the
sample checks, and the consequence check sees it only once two aid groups are gated out (~3 s
for a yaw offset on an approach, where GNSS sees the yaw only through the small horizontal
acceleration). The camera sees it at once: the attitude each vision fix implies, against the
attitude the raw gyro integrates to, drifts at the gyro's rate error. Over the fixes of the
last ``RATE_WINDOW_S`` the misalignment ``psi_k`` (body axes) is fitted by a constant plus a
ramp ``beta (t_k - t_c)+`` from an onset ``t_c`` (each fix time a candidate: a generalised
likelihood ratio of a rate-error onset); ``beta' (P_beta + sigma_b^2 I)^-1 beta`` against
chi-square(3) says whether the gyro's rate differs from the camera's, the fit's residual
whether the fixes agree with *one* rate error (a vision fault, an outlier or a frozen image,
does not: it does not blame the gyro). Independent of the filter's estimate (it compares two
raw sensors), so it is not fooled by an estimate that followed the fault.

Pure numpy: no GTSAM, no filter state; :class:`fusion.filter.NavigationFilter` and
:class:`fusion.ekf.EkfFilter` decide what to do with a verdict (``docs/fusion.md``).
"""
from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from fusion.options import ImuMonitorOptions

NS = 1_000_000_000
GYRO, ACCEL = "gyro", "accelerometer"
#: aid sensor name (``fusion.outputs.Sensor`` value) -> independent group
AID_GROUPS = {"gnss": "gnss", "gnss_velocity": "gnss", "vision": "vision", "baro": "baro",
              "ils_localizer": "ils", "ils_glideslope": "ils"}
#: consequence trips further apart than this are counted as separate events, not one fault
#: (``ImuMonitorOptions.consequence_limit`` counts the trips within it), ns
CONSEQUENCE_SPAN_NS = 30 * NS
#: rejection reasons of the consequence check: the innovation gate (the aid disagrees with the
#: propagated state); anything else (too old, flag down, ...) says nothing about the IMU
GATE_REASON = "innovation_gate"
#: a consequence trip needs vision, when it has attempts in the window, among the rejected
#: groups: two other aids rejected together while the camera's pose fuses are a fault of those
#: aids (``docs/fusion.md``, IMU-fault monitoring)
VISION_VETO = True
#: the rate check against vision (:class:`GyroVisionCheck`): fixes of one camera within this
#: span, s, make one fit (a 0.3 rad/s offset is 0.3 rad after it; nominal fixes of 0.1-0.3 deg)
RATE_WINDOW_S = 1.0
#: ... fixes after the onset a ramp needs (one outlying fix cannot make a ramp on its own)
RATE_MIN_AFTER_ONSET = 3
#: ... chi-square(3) statistic of the rate error above which it is declared (tail 1e-9: the
#: check runs at every fix over about ten onsets; the largest of 18 nominal approaches, 3 800
#: fixes, was 31.9, docs/fusion.md)
RATE_LIMIT = 44.84
#: ... the fit's residual chi-square tail below which the fixes do not fit one rate error
#: (a vision fault, not the gyro's)
RATE_RESIDUAL_TAIL = 1e-4
#: ... consecutive fixes that must each declare it
RATE_CONFIRM = 2
#: ... the rotation variances a usable fix has, rad^2 (1 urad to 1 rad standard deviation)
RATE_MIN_VARIANCE, RATE_MAX_VARIANCE = 1e-12, 1.0
#: ... raw gyro samples kept for the integration between fixes (beyond: the fits start again)
RATE_MAX_SAMPLES = 4096


@dataclass(frozen=True)
class ImuFault:
    """A state change of one IMU sensor.

    Attributes:
        sensor: ``"gyro"`` or ``"accelerometer"``.
        faulty: True when the sensor is declared faulty, False when it recovered.
        check: ``"stuck"``, ``"saturated"``, ``"implausible"`` or ``"recovered"``.
        onset_t_ns: first sample of the faulty run (for a recovery: the first healthy sample).
        t_ns: the sample at which the decision was taken.
        detail: the numbers, for the event and the log.
    """

    sensor: str
    faulty: bool
    check: str
    onset_t_ns: int
    t_ns: int
    detail: str


def _fmt(v: tuple[float, ...]) -> str:
    return ", ".join(f"{x:.6g}" for x in v)


class _Channel:
    """The checks of one 3-axis sensor."""

    def __init__(self, name: str, o: ImuMonitorOptions, full_range: float, limit: float,
                 unit: str, stuck_check: bool) -> None:
        self.name, self.o, self.unit = name, o, unit
        self.full_range, self.limit = full_range, limit
        self.stuck_check = stuck_check
        self.last: tuple[float, float, float] | None = None
        self.same_n = 0
        self.same_t0 = 0
        self.sat_n = 0
        self.sat_t0 = 0
        self.high_t0: int | None = None
        self.faulty = False
        self.healthy_t0: int | None = None
        #: recent samples that passed the checks (for the constant-force bridge); longer than
        #: the bridge's history: the last ones may belong to a run not declared yet
        self.recent: deque[tuple[int, np.ndarray]] = deque(
            maxlen=2 * o.history_samples + o.stuck_samples + o.saturation_samples)
        self.bridge_value = np.zeros(3)

    def _checks(self, t: int, v: np.ndarray) -> tuple[str, int, str] | None:
        # plain floats: three numpy calls per sample and sensor cost more than the checks (the
        # monitor was 10-17 % of a replay's CPU); the detail text only when a check fires
        o = self.o
        x, y, z = vt = tuple(v.tolist())
        if vt == self.last:  # float equality: -0.0 == 0.0, NaN never repeats
            self.same_n += 1
        else:
            self.same_n, self.same_t0 = 1, t
        self.last = vt
        sat = o.saturation_fraction * self.full_range
        if abs(x) >= sat or abs(y) >= sat or abs(z) >= sat:
            if self.sat_n == 0:
                self.sat_t0 = t
            self.sat_n += 1
        else:
            self.sat_n = 0
        norm = math.hypot(x, y, z)  # scaled: no overflow; NaN unless an axis is infinite
        if norm > self.limit:
            if self.high_t0 is None:
                self.high_t0 = t
        else:
            self.high_t0 = None
        if self.stuck_check and o.stuck_samples > 0 and self.same_n >= o.stuck_samples:
            return ("stuck", self.same_t0, f"{self.same_n} bit-identical samples ({_fmt(vt)}) "
                    f"{self.unit} since t={self.same_t0} ns")
        if o.saturation_samples > 0 and self.sat_n >= o.saturation_samples:
            return ("saturated", self.sat_t0, f"{self.sat_n} samples at the range limit "
                    f"({_fmt(vt)}; range {self.full_range:g} {self.unit}) since t={self.sat_t0} ns")
        if self.high_t0 is not None and t - self.high_t0 >= o.implausible_hold_s * NS:
            return ("implausible", self.high_t0, f"|{_fmt(vt)}| = {norm:.4g} {self.unit} above "
                    f"{self.limit:g} {self.unit} for {(t - self.high_t0) / NS:.2f} s "
                    f"(longer than {o.implausible_hold_s:g} s)")
        return None

    def update(self, t: int, v: np.ndarray) -> ImuFault | None:
        bad = self._checks(t, v)
        if not self.faulty:
            if bad is None:
                self.recent.append((t, v))
                return None
            check, onset, detail = bad
            self.faulty = True
            self.healthy_t0 = None
            # the samples since the onset are not healthy: the bridge comes from before it
            good = [x for tt, x in self.recent if tt < onset]
            self.bridge_value = (np.zeros(3) if self.name == GYRO or not good
                                 else np.mean(good[-self.o.history_samples:], axis=0))
            self.recent.clear()
            return ImuFault(self.name, True, check, onset, t, detail)
        if bad is not None:
            self.healthy_t0 = None
            return None
        if self.healthy_t0 is None:
            self.healthy_t0 = t
        self.recent.append((t, v))
        if t - self.healthy_t0 >= self.o.recovery_s * NS:
            self.faulty = False
            return ImuFault(self.name, False, "recovered", self.healthy_t0, t,
                            f"every check passed for {(t - self.healthy_t0) / NS:.2f} s")
        return None


class ImuMonitor:
    """Direct checks on each IMU sample (module docstring).

    Args:
        options: :class:`fusion.options.ImuMonitorOptions`.
        noiseless: the samples come from a noiseless simulation (exact repeats are possible):
            the stuck check is off.
    """

    def __init__(self, options: ImuMonitorOptions, noiseless: bool = False) -> None:
        self.options = options
        self.gyro = _Channel(GYRO, options, options.gyro_range_radps, options.max_rate_radps,
                             "rad/s", not noiseless)
        self.accel = _Channel(ACCEL, options, options.accel_range_mps2,
                              options.max_specific_force_mps2, "m/s^2", not noiseless)
        #: the gyro against the vision fixes' attitude (:class:`GyroVisionCheck`)
        self.rate = GyroVisionCheck()

    @property
    def faulty(self) -> bool:
        """Either sensor is declared faulty (its samples are bridged)."""
        return self.gyro.faulty or self.accel.faulty

    def faulty_sensors(self) -> tuple[str, ...]:
        return tuple(c.name for c in (self.gyro, self.accel) if c.faulty)

    def check(self, t_ns: int, f_BinB_mps2: np.ndarray, omega_BinB_radps: np.ndarray) -> list[ImuFault]:
        """Run the checks on one sample; returns the state changes it caused (usually none)."""
        if not self.options.enabled:
            return []
        out = []
        self.rate.gyro(int(t_ns), omega_BinB_radps)
        for ch, v in ((self.gyro, omega_BinB_radps), (self.accel, f_BinB_mps2)):
            change = ch.update(int(t_ns), np.asarray(v, dtype=float))
            if change is not None:
                out.append(change)
        return out

    def vision_fix(self, camera: str, t_ns: int, q_CtoR_wxyz, cov_pose, cov_scale: float,
                   R_BtoC: np.ndarray, gyro_bias_sigma_radps: float) -> "RateError | None":
        """One vision fix for the rate check (:class:`GyroVisionCheck`): the record's attitude
        quaternion and 6x6 pose covariance (rotation first, camera tangent) times
        ``cov_scale``; not while a sensor is bridged (its samples are not the gyro's) nor with
        the checks off. A fix whose values are unusable is counted (``rate.fixes_skipped``)."""
        if not self.options.enabled or self.faulty:
            return None
        try:
            q = tuple(float(x) for x in q_CtoR_wxyz)
            P = np.asarray(cov_pose, dtype=float) * float(cov_scale)
            t = int(t_ns)
        except (TypeError, ValueError, OverflowError):
            self.rate.fixes_skipped += 1
            return None
        n = math.sqrt(sum(x * x for x in q)) if len(q) == 4 else math.nan
        if not (math.isfinite(n) and n > 1e-9 and P.shape == (6, 6)):
            self.rate.fixes_skipped += 1
            return None
        return self.rate.fix(camera, t, _quat_matrix(q), P[:3, :3], R_BtoC, gyro_bias_sigma_radps)

    def bridge(self, f_BinB_mps2: np.ndarray, omega_BinB_radps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The sample to integrate instead: each faulty sensor's output replaced by its bridge
        (gyro: zero rate; accelerometer: the mean of its last healthy samples)."""
        f = self.accel.bridge_value if self.accel.faulty else np.asarray(f_BinB_mps2, float)
        w = self.gyro.bridge_value if self.gyro.faulty else np.asarray(omega_BinB_radps, float)
        return f, w


def _quat_mul(a: tuple[float, float, float, float], b: tuple[float, float, float, float]):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _quat_exp(wx: float, wy: float, wz: float, dt: float) -> tuple[float, float, float, float]:
    """``Exp(omega dt)`` as a unit quaternion (w, x, y, z)."""
    hx, hy, hz = 0.5 * wx * dt, 0.5 * wy * dt, 0.5 * wz * dt
    h = math.sqrt(hx * hx + hy * hy + hz * hz)
    k = math.sin(h) / h if h > 1e-8 else 1.0 - h * h / 6.0
    return (math.cos(h), k * hx, k * hy, k * hz)


def _quat_matrix(q: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (``Log``; angles below pi - 1e-6)."""
    c = max(-1.0, min(1.0, 0.5 * (float(np.trace(R)) - 1.0)))
    th = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    k = 0.5 + th * th / 12.0 if th < 1e-4 else 0.5 * th / math.sin(th)
    return k * v


@functools.lru_cache(maxsize=256)
def _residual_limit(dof: int) -> float:
    from scipy import stats

    return float(stats.chi2.isf(RATE_RESIDUAL_TAIL, dof))


@dataclass(frozen=True)
class RateError:
    """The rate check declared a gyro rate error against a camera.

    Attributes:
        t_ns: capture time of the fix that completed it.
        camera: the camera it was found against.
        rate_BinB_radps: the gyro's rate error, body axes (the gyro reads ``omega + rate``).
        onset_t_ns: the fitted onset (the fix time the ramp starts at).
        statistic: ``beta' (P_beta + sigma_b^2 I)^-1 beta`` (chi-square(3) without a fault).
        detail: the numbers, for the event and the log.
    """

    t_ns: int
    camera: str
    rate_BinB_radps: np.ndarray
    onset_t_ns: int
    statistic: float
    detail: str


class GyroVisionCheck:
    """The raw gyro against the vision fixes' attitude (module docstring).

    Fed every raw gyro sample (:meth:`gyro`, samples held over ``[t_k, t_k+1)`` as the
    preintegration holds them) and every vision fix (:meth:`fix`: the camera's attitude in R,
    the rotation block of its covariance in the camera's tangent, the mount). The gyro is
    integrated only between fixes (nothing per sample but a deque append). Per camera, the
    misalignment ``C_k = R_BtoR(vision) R_BtoW(gyro)^T`` of each fix against the window's
    oldest fix (whose error is common to all, absorbed by the intercept) in body axes,
    ``psi_k = R_BtoW_k^T Log(C_0^T C_k)``, is ``-rate (t_k - t_c)+`` plus the fix's error
    (covariance ``R_CtoB P_rot R_CtoB^T``). After a declaration the check is latched: the raw
    gyro still carries the offset, and the filter has freed the bias state to absorb it.
    """

    def __init__(self) -> None:
        self._samples: deque[tuple[int, float, float, float]] = deque()
        self._q = (1.0, 0.0, 0.0, 0.0)  # the integrated attitude B -> W at _t
        self._t: int | None = None
        self._fixes: dict[str, deque[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = {}
        self._over: dict[str, int] = {}
        self.tripped: RateError | None = None
        self.fixes_used = 0
        self.fixes_skipped = 0  # out of order, ahead of the gyro, not finite, no covariance
        self.fixes_repeated = 0  # bit-identical to the camera's previous fix (a frozen image)
        self._last_fix: dict[str, np.ndarray] = {}
        self.max_statistic = 0.0  # the largest statistic of a fit that agreed with one rate

    def reset(self) -> None:
        """Forget the fixes (the gyro integration goes on)."""
        self._fixes.clear()
        self._over.clear()

    def gyro(self, t_ns: int, omega_BinB_radps) -> None:
        try:  # the array's own list: a third of the generator's cost per sample
            v = omega_BinB_radps.tolist() if isinstance(omega_BinB_radps, np.ndarray) else omega_BinB_radps
            wx, wy, wz = float(v[0]), float(v[1]), float(v[2])
            if len(v) != 3:
                return
        except (TypeError, ValueError, IndexError):
            return
        if not (math.isfinite(wx) and math.isfinite(wy) and math.isfinite(wz)):
            return
        if self._samples and t_ns <= self._samples[-1][0]:
            return  # not newer: the timeline rejects it
        self._samples.append((t_ns, wx, wy, wz))
        if len(self._samples) > RATE_MAX_SAMPLES:  # no fix for a long while: start again
            self._samples.popleft()
            self._t = None
            self.reset()

    def _integrate_to(self, t_ns: int) -> np.ndarray | None:
        """``R_BtoW`` at ``t_ns`` (None: before the integrated time or after the last sample)."""
        smp = self._samples
        if not smp or t_ns > smp[-1][0] or (self._t is not None and t_ns < self._t):
            return None
        if self._t is None or self._t < smp[0][0]:
            if t_ns < smp[0][0]:
                return None
            self._t, self._q = smp[0][0], (1.0, 0.0, 0.0, 0.0)
            self.reset()  # a new integration: the fixes against the old one mean nothing
        q, t = self._q, self._t
        while len(smp) >= 2 and smp[1][0] <= t_ns:  # whole intervals [t_k, t_k+1) up to t_ns
            t_k, wx, wy, wz = smp.popleft()
            t1 = smp[0][0]
            if t1 > t:
                q = _quat_mul(q, _quat_exp(wx, wy, wz, (t1 - max(t, t_k)) / NS))
                t = t1
        t_k, wx, wy, wz = smp[0]  # the sample held over t_ns
        if t_ns > t:
            q = _quat_mul(q, _quat_exp(wx, wy, wz, (t_ns - max(t, t_k)) / NS))
            t = t_ns
        n = math.sqrt(sum(x * x for x in q))
        self._q, self._t = tuple(x / n for x in q), t
        return _quat_matrix(self._q)

    def fix(self, camera: str, t_ns: int, R_CtoR: np.ndarray, cov_rot_C: np.ndarray,
            R_BtoC: np.ndarray, gyro_bias_sigma_radps: float) -> RateError | None:
        """One vision fix; returns the declaration when this fix completes it."""
        if self.tripped is not None:
            return None
        R_CtoR = np.asarray(R_CtoR, float)
        R_BtoC = np.asarray(R_BtoC, float)
        P = np.asarray(cov_rot_C, float)
        if (R_CtoR.shape != (3, 3) or R_BtoC.shape != (3, 3) or P.shape != (3, 3)
                or not (np.isfinite(R_CtoR).all() and np.isfinite(R_BtoC).all() and np.isfinite(P).all())):
            self.fixes_skipped += 1
            return None
        P_B = R_BtoC.T @ (0.5 * (P + P.T)) @ R_BtoC
        ev = np.linalg.eigvalsh(P_B)
        if not (RATE_MIN_VARIANCE <= ev[0] and ev[-1] <= RATE_MAX_VARIANCE):
            self.fixes_skipped += 1  # not a covariance a fix of an attitude can have
            return None
        W = np.linalg.inv(P_B)
        last = self._last_fix.get(camera)
        if last is not None and np.array_equal(last, R_CtoR):
            # a frozen image (the same fix again): no measurement of the rotation since, and
            # during a turn it would look like a rate error of the gyro
            self.fixes_repeated += 1
            return None
        self._last_fix[camera] = R_CtoR
        R_g = self._integrate_to(int(t_ns))
        if R_g is None:
            self.fixes_skipped += 1
            return None
        C = (R_CtoR @ R_BtoC) @ R_g.T  # W -> R
        h = self._fixes.setdefault(camera, deque())
        t = int(t_ns)
        h.append((t, C, R_g, W))
        while h and h[0][0] < t - int(RATE_WINDOW_S * NS):
            h.popleft()
        self.fixes_used += 1
        found = self._fit(h, float(gyro_bias_sigma_radps))
        if found is None:
            self._over[camera] = 0
            return None
        self._over[camera] = self._over.get(camera, 0) + 1
        if self._over[camera] < RATE_CONFIRM:
            return None
        rate, onset, stat, n, q, dof = found
        deg = np.degrees(rate)
        self.tripped = RateError(
            t, camera, rate, onset, stat,
            f"gyro rate error ({_fmt(tuple(rate))}) rad/s = ({_fmt(tuple(deg))}) deg/s in body "
            f"axes against camera {camera!r}: {n} fixes over the last {RATE_WINDOW_S:g} s fit one "
            f"rate error from t={onset} ns (statistic {stat:.1f} above {RATE_LIMIT:g}, chi-square(3); "
            f"residual {q:.1f} for {dof} degrees of freedom) on {RATE_CONFIRM} fixes in a row")
        return self.tripped

    def _fit(self, h, sigma_b: float):
        """The strongest ramp onset that fits the window: (rate, onset, statistic, fixes,
        residual, dof) above the limit, or None. Every onset at once (numpy over the onsets:
        one fit per onset was 1.5-1.9 ms a fix)."""
        if len(h) < RATE_MIN_AFTER_ONSET + 2:
            return None
        t0, C0, _, _ = h[0]
        rest = list(h)[1:]
        n = len(rest)
        t_last = rest[-1][0]
        tau = np.array([(t - t_last) / NS for t, _, _, _ in rest])
        psi = np.array([R_g.T @ so3_log(C0.T @ C) for _, C, R_g, _ in rest])  # (n, 3)
        W = np.array([w for _, _, _, w in rest])  # (n, 3, 3)
        # onsets: before the window (a ramp through every fix), then at each fix with at least
        # RATE_MIN_AFTER_ONSET fixes after it
        c = np.concatenate([[(t0 - t_last) / NS], tau[:n - RATE_MIN_AFTER_ONSET]])
        U = np.maximum(0.0, tau[None, :] - c[:, None])  # (m, n)
        m = len(c)
        Wpsi = np.einsum("nij,nj->ni", W, psi)
        A = np.empty((m, 6, 6))
        A[:, :3, :3] = W.sum(axis=0)
        A[:, :3, 3:] = np.einsum("mn,nij->mij", U, W)
        A[:, 3:, :3] = np.transpose(A[:, :3, 3:], (0, 2, 1))
        A[:, 3:, 3:] = np.einsum("mn,nij->mij", U * U, W)
        b = np.empty((m, 6))
        b[:, :3] = Wpsi.sum(axis=0)
        b[:, 3:] = U @ Wpsi
        try:
            A_inv = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            return None  # degenerate times (every fix at one instant): no rate to fit
        sol = np.einsum("mij,mj->mi", A_inv, b)
        a, beta = sol[:, :3], sol[:, 3:]
        r = psi[None, :, :] - a[:, None, :] - U[:, :, None] * beta[:, None, :]  # (m, n, 3)
        q = np.einsum("mni,nij,mnj->m", r, W, r)
        dof = 3 * n - 6
        fits = q <= _residual_limit(dof) if dof > 0 else np.ones(m, bool)
        if not fits.any():
            return None  # the fixes do not fit one rate error from any onset
        P = A_inv[:, 3:, 3:] + sigma_b ** 2 * np.eye(3)
        stat = np.einsum("mi,mi->m", beta, np.linalg.solve(P, beta[:, :, None])[:, :, 0])
        stat = np.where(fits, stat, -np.inf)
        k = int(np.argmax(stat))
        self.max_statistic = max(self.max_statistic, float(stat[k]))
        if not stat[k] > RATE_LIMIT:
            return None
        onset = t_last + int(round(float(c[k]) * NS))
        return (-beta[k], onset, float(stat[k]), n + 1, float(q[k]), dof)  # psi = -rate (t - t_c)+


@dataclass(frozen=True)
class AidRejection:
    """The consequence check tripped: ``groups`` were rejected together over ``window_s``."""

    t_ns: int
    groups: dict[str, tuple[int, int]]  # group -> (rejected, gated attempts)
    detail: str
    trips: int = 1  #: this trip's number among trips within CONSEQUENCE_SPAN_NS of each other
    declared_faulty: bool = False  #: ``trips`` reached ``consequence_limit``: inflate the IMU noise


class AidRejectionMonitor:
    """Consequence check (module docstring): fed every ``AidStatus``, trips when the
    independent aid groups are rejected at the gate persistently and together."""

    def __init__(self, options: ImuMonitorOptions) -> None:
        self.options = options
        self._hist: dict[str, deque[tuple[int, bool]]] = {}
        self._last_trip_ns: int | None = None
        self._trips = 0  # trips within CONSEQUENCE_SPAN_NS of one another (kept by reset)
        self.vetoed = 0  # attempts that completed a trip but for vision fusing well (VISION_VETO)

    def reset(self) -> None:
        """Forget the history (after a re-initialisation the old innovations mean nothing)."""
        self._hist.clear()

    def observe(self, sensor: str, t_ns: int, fused: bool, reason: str) -> AidRejection | None:
        """One fusion attempt; returns the trip when this attempt completes it."""
        o = self.options
        group = AID_GROUPS.get(sensor)
        if group is None or not o.enabled or o.consequence_min_groups <= 0:
            return None
        if not fused and reason != GATE_REASON:
            return None  # not a verdict on the estimate
        h = self._hist.setdefault(sensor, deque())
        t = int(t_ns)
        h.append((t, not fused))
        cutoff = t - int(o.consequence_window_s * NS)
        while h and h[0][0] < cutoff:
            h.popleft()
        if fused:
            return None
        stats: dict[str, tuple[int, int]] = {}
        for name, hist in self._hist.items():
            while hist and hist[0][0] < cutoff:
                hist.popleft()
            n = len(hist)
            r = sum(1 for _, rej in hist if rej)
            # a group counts when one of its sensors is rejected persistently (GNSS velocity
            # sees an attitude error before GNSS position does); an aid fusing well does not
            # clear the IMU (baro and ILS do not see a yaw error)
            if n >= o.consequence_min_attempts and r >= o.consequence_reject_fraction * n:
                g = AID_GROUPS[name]
                if g not in stats or r / n > stats[g][0] / stats[g][1]:
                    stats[g] = (r, n)
        if len(stats) < o.consequence_min_groups:
            return None
        if VISION_VETO and "vision" not in stats:
            vis = self._hist.get("vision")
            if vis is not None and len(vis) >= o.consequence_min_attempts:
                # the camera measures the whole pose, attitude and position: a propagation
                # wrong enough to be gated out by two aids would be gated out by vision too
                # (a yaw offset: vision first; an accelerometer offset: vision with GNSS).
                # Vision fusing well makes the rejected aids the suspects, not the IMU
                self.vetoed += 1
                return None
        if self._last_trip_ns is None or t - self._last_trip_ns > CONSEQUENCE_SPAN_NS:
            self._trips = 0  # trips that far apart are not one fault
        self._trips += 1
        self._last_trip_ns = t
        self._hist.clear()
        words = ", ".join(f"{g} {r}/{n}" for g, (r, n) in sorted(stats.items()))
        return AidRejection(t, stats, f"aids rejected at the gate together over the last "
                                      f"{o.consequence_window_s:g} s: {words}", self._trips,
                            bool(o.consequence_limit) and self._trips >= o.consequence_limit)


def bridge_noise(noise, options: ImuMonitorOptions, sensors: tuple[str, ...],
                 bias_priors: bool | tuple[str, ...] = False):
    """``noise`` (a resolved :class:`fusion.options.ImuNoise`) with the densities of the
    bridged ``sensors`` raised to the bridge's (never lowered); with ``bias_priors`` (the IMU
    declared faulty by the consequence check, its raw samples still integrated) the bias priors
    too, so a plausible offset can be absorbed by the bias states: True for both sensors, or
    the sensors whose prior to raise (the rate check: ``("gyro",)`` with no bridged sensor, the
    gyro's samples being right but for the offset)."""
    from dataclasses import replace

    kw = {}
    priors = (GYRO, ACCEL) if bias_priors is True else tuple(bias_priors or ())
    if GYRO in priors:
        kw["gyro_bias_prior"] = max(noise.gyro_bias_prior, options.bridge_gyro_bias_prior)
    if ACCEL in priors:
        kw["accel_bias_prior"] = max(noise.accel_bias_prior, options.bridge_accel_bias_prior)
    if GYRO in sensors:
        kw["gyro_noise_density"] = max(noise.gyro_noise_density, options.bridge_gyro_noise_density)
        kw["gyro_bias_rw"] = max(noise.gyro_bias_rw, options.bridge_gyro_bias_rw)
    if ACCEL in sensors:
        kw["accel_noise_density"] = max(noise.accel_noise_density, options.bridge_accel_noise_density)
        kw["accel_bias_rw"] = max(noise.accel_bias_rw, options.bridge_accel_bias_rw)
    return replace(noise, **kw) if kw else noise
