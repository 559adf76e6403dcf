"""IMU-fault monitoring: checks on the raw samples and on what the aids say about the propagation.

The IMU is the one sensor every estimate shares: a gyro that reports a plausible but wrong rate
bends every predicted state, and the aids (GNSS, vision, baro, ILS) are then gated out one after
the other, each "inconsistent with the estimate". Input validation cannot see it (the values are
inside the absurd bounds of :mod:`fusion.timeline`). Two kinds of checks can:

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
against the propagation is what allows re-initialising from them.

Pure numpy: no GTSAM, no filter state; :class:`fusion.filter.NavigationFilter` and
:class:`fusion.ekf.EkfFilter` decide what to do with a verdict (``docs/fusion.md``).
"""
from __future__ import annotations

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
        for ch, v in ((self.gyro, omega_BinB_radps), (self.accel, f_BinB_mps2)):
            change = ch.update(int(t_ns), np.asarray(v, dtype=float))
            if change is not None:
                out.append(change)
        return out

    def bridge(self, f_BinB_mps2: np.ndarray, omega_BinB_radps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The sample to integrate instead: each faulty sensor's output replaced by its bridge
        (gyro: zero rate; accelerometer: the mean of its last healthy samples)."""
        f = self.accel.bridge_value if self.accel.faulty else np.asarray(f_BinB_mps2, float)
        w = self.gyro.bridge_value if self.gyro.faulty else np.asarray(omega_BinB_radps, float)
        return f, w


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
                 bias_priors: bool = False):
    """``noise`` (a resolved :class:`fusion.options.ImuNoise`) with the densities of the
    bridged ``sensors`` raised to the bridge's (never lowered); with ``bias_priors`` (the IMU
    declared faulty by the consequence check, its raw samples still integrated) the bias priors
    too, so a plausible offset can be absorbed by the bias states."""
    from dataclasses import replace

    kw = {}
    if bias_priors:
        kw["gyro_bias_prior"] = max(noise.gyro_bias_prior, options.bridge_gyro_bias_prior)
        kw["accel_bias_prior"] = max(noise.accel_bias_prior, options.bridge_accel_bias_prior)
    if GYRO in sensors:
        kw["gyro_noise_density"] = max(noise.gyro_noise_density, options.bridge_gyro_noise_density)
        kw["gyro_bias_rw"] = max(noise.gyro_bias_rw, options.bridge_gyro_bias_rw)
    if ACCEL in sensors:
        kw["accel_noise_density"] = max(noise.accel_noise_density, options.bridge_accel_noise_density)
        kw["accel_bias_rw"] = max(noise.accel_bias_rw, options.bridge_accel_bias_rw)
    return replace(noise, **kw) if kw else noise
