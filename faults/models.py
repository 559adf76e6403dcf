"""Fault models: composable wrappers that degrade a measurement stream as a real sensor fails.

Each fault applies to one record type, inside a :class:`Window` (by time since the start of the
run and/or by distance to the threshold), with a magnitude and a seed. ``apply_faults`` runs a
list of faults over the records of a run (in capture order), each fault seeing the output of the
previous one, and returns the records sorted by arrival as a consumer receives them.

Taxonomy (every type is one class below):

| sensor | faults |
| --- | --- |
| GNSS/SBAS | step bias, slow ramp, noise inflation, outage, intermittent dropouts, frozen output, extra latency, time jump, SBAS loss, jamming (rising noise, then loss), spoofing (coherent pull-off) |
| ILS | localizer / glideslope bias, noise, beam bends, signal loss with or without the flag, false glideslope lobe |
| barometer | step, drift, wrong QNH |
| camera/vision | dropouts, extra delay and jitter, false detections, frozen frames |
| any sensor | off, stuck, garbage, wrong, slow, delayed, intermittent (PX4 failure injection) |

ArduPilot SITL's GPS faults map to: glitch offset = ``GnssStep``, noise = ``GnssNoise``,
altitude drift = ``GnssRamp`` with a down rate, lag = ``GnssLatency``.

Positions are changed in the local NED frame N of the runway through ``datasets.geodesy`` (the
one WGS84 module); a fault never creates NaN or an invalid record, and never changes a record it
does not own.
"""
from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field, replace
from typing import Callable, ClassVar, Iterable, Sequence

import numpy as np

from datasets import atmosphere
from datasets.frames import R_from_quat_wxyz, quat_wxyz_from_R, so3_exp
from datasets.geodesy import LocalFrame
from datasets.records import (BaroSample, CameraExposure, GnssFix, GnssFixType, IlsDeviation,
                              ImuSample, Record, VisionFix)

NS = 1_000_000_000

#: distance to the threshold (m, positive before it) of the aircraft at a time (ns)
DistanceOf = Callable[[int], float]


@dataclass(frozen=True)
class Window:
    """When a fault is active: all given conditions must hold.

    Attributes:
        start_s, end_s: seconds since the start of the run (``FaultContext.t0_ns``).
        from_distance_m, to_distance_m: active while the distance to the threshold is at most
            ``from_distance_m`` and at least ``to_distance_m`` (the approach flies from large
            distances to small ones).
    """

    start_s: float | None = None
    end_s: float | None = None
    from_distance_m: float | None = None
    to_distance_m: float | None = None

    def __post_init__(self) -> None:
        for name in ("start_s", "end_s", "from_distance_m", "to_distance_m"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"window {name} must be finite")
        if self.start_s is not None and self.end_s is not None and self.end_s < self.start_s:
            raise ValueError("window end_s is before start_s")
        if (self.from_distance_m is not None and self.to_distance_m is not None
                and self.to_distance_m > self.from_distance_m):
            raise ValueError("window to_distance_m must be <= from_distance_m")

    def active(self, t_ns: int, ctx: "FaultContext") -> bool:
        s = (t_ns - ctx.t0_ns) / NS
        if self.start_s is not None and s < self.start_s:
            return False
        if self.end_s is not None and s > self.end_s:
            return False
        if self.from_distance_m is not None or self.to_distance_m is not None:
            if ctx.distance_of is None:
                raise ValueError("a distance window needs FaultContext.distance_of")
            d = ctx.distance_of(t_ns)
            if self.from_distance_m is not None and d > self.from_distance_m:
                return False
            if self.to_distance_m is not None and d < self.to_distance_m:
                return False
        return True


@dataclass(frozen=True)
class FaultContext:
    """What faults know of the run.

    Attributes:
        frame: the runway's local frame (NED offsets of GNSS positions are applied in it).
        t0_ns: start of the run (window times count from it).
        distance_of: distance to the threshold at a time, for distance windows.
        qnh_hpa: the QNH the consumer converts baro pressure with (for ``BaroWrongQnh``).
        elevation_amsl_m: AMSL elevation of the frame origin (for baro offsets in metres).
    """

    frame: LocalFrame
    t0_ns: int = 0
    distance_of: DistanceOf | None = None
    qnh_hpa: float = 1013.25
    elevation_amsl_m: float = 0.0


@dataclass
class _Run:
    """Per-pass state of one fault (onset time, held values, random stream)."""

    rng: np.random.Generator
    onset_ns: int | None = None
    held: object | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Fault(abc.ABC):
    """One fault: a window, a seed, and what it does to the records of its type.

    Subclasses set ``RECORD`` and implement :meth:`transform`, which returns the records that
    replace one input record while the window is active (empty: dropped).
    """

    window: Window = Window()
    seed: int = 0
    RECORD: ClassVar[type[Record]] = Record
    NAME: ClassVar[str] = ""

    def transform(self, rec: Record, elapsed_s: float, run: _Run, ctx: FaultContext) -> list[Record]:
        raise NotImplementedError

    def on_inactive(self, rec: Record, run: _Run, ctx: FaultContext) -> list[Record]:
        """Records outside the window pass unchanged (some faults keep an effect after it)."""
        return [rec]

    def kinds(self) -> tuple[type[Record], ...]:
        """The record types this fault changes."""
        return (self.RECORD,)

    def validate(self) -> None:
        """Raise ValueError for magnitudes that make no sense (checked before a pass)."""

    def apply(self, records: Sequence[Record], ctx: FaultContext) -> list[Record]:
        """This fault over a capture-ordered list; other record types pass untouched."""
        self.validate()
        kinds = self.kinds()
        run = _Run(np.random.default_rng(self.seed))
        out: list[Record] = []
        for rec in records:
            if not isinstance(rec, kinds):
                out.append(rec)
            elif self.window.active(rec.t_ns, ctx):
                if run.onset_ns is None:
                    run.onset_ns = rec.t_ns
                out.extend(self.transform(rec, (rec.t_ns - run.onset_ns) / NS, run, ctx))
            else:
                out.extend(self.on_inactive(rec, run, ctx))
        return out


@dataclass(frozen=True)
class SensorFault(Fault):
    """A fault that applies to any sensor, chosen by ``sensor`` (a key of :data:`SENSORS`)."""

    sensor: str = "gnss"

    def kinds(self) -> tuple[type[Record], ...]:
        if self.sensor not in SENSORS:
            raise ValueError(f"unknown sensor {self.sensor!r} (known: {', '.join(SENSORS)})")
        return SENSORS[self.sensor]


def apply_faults(records: Iterable[Record], faults: Sequence[Fault], ctx: FaultContext) -> list[Record]:
    """Apply ``faults`` in order; returns the records sorted by arrival (then capture) time."""
    recs = sorted(records, key=lambda r: r.t_ns)
    for f in faults:
        recs = sorted(f.apply(recs, ctx), key=lambda r: r.t_ns)
    return sorted(recs, key=lambda r: (getattr(r, "arrival_t_ns", r.t_ns), r.t_ns))


# --- GNSS --------------------------------------------------------------------------------------
def _shift_fix(fix: GnssFix, ctx: FaultContext, dp_N: np.ndarray, dv_N: np.ndarray | None = None,
               **changes: object) -> GnssFix:
    p = ctx.frame.geodetic_to_ned(fix.lat_deg, fix.lon_deg, fix.height_m) + dp_N
    lat, lon, h = ctx.frame.ned_to_geodetic(p)
    v = fix.v_inN_mps + (dv_N if dv_N is not None else 0.0)
    return replace(fix, lat_deg=float(lat), lon_deg=float(lon), height_m=float(h), v_inN_mps=v,
                   **changes)


def _vec(v: Sequence[float], name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers (north, east, down)")
    return a


@dataclass(frozen=True)
class GnssStep(Fault):
    """Step bias: position + ``offset_inN_m`` from the onset (ArduPilot SITL 'glitch')."""

    offset_inN_m: tuple[float, float, float] = (10.0, 0.0, 0.0)
    RECORD = GnssFix
    NAME = "gnss.step"

    def transform(self, rec, elapsed_s, run, ctx):
        return [_shift_fix(rec, ctx, _vec(self.offset_inN_m, "offset_inN_m"))]


@dataclass(frozen=True)
class GnssRamp(Fault):
    """Slowly growing error: position + ``rate_inN_mps * t`` since the onset (velocity unchanged,
    as the classical undetected ramp; 0.01-1 m/s)."""

    rate_inN_mps: tuple[float, float, float] = (0.5, 0.0, 0.0)
    RECORD = GnssFix
    NAME = "gnss.ramp"

    def transform(self, rec, elapsed_s, run, ctx):
        return [_shift_fix(rec, ctx, _vec(self.rate_inN_mps, "rate_inN_mps") * elapsed_s)]


@dataclass(frozen=True)
class GnssNoise(Fault):
    """Noise inflation: extra white position noise ``sigma_m`` per axis (reported accuracy kept,
    unless ``honest`` — then the receiver reports the inflated accuracy)."""

    sigma_m: float = 5.0
    velocity_sigma_mps: float = 0.0
    honest: bool = False
    RECORD = GnssFix
    NAME = "gnss.noise"

    def transform(self, rec, elapsed_s, run, ctx):
        dp = run.rng.standard_normal(3) * self.sigma_m
        dv = run.rng.standard_normal(3) * self.velocity_sigma_mps
        ch = {}
        if self.honest:
            ch = {"h_acc_m": float(np.hypot(rec.h_acc_m, self.sigma_m)),
                  "v_acc_m": float(np.hypot(rec.v_acc_m, self.sigma_m))}
        return [_shift_fix(rec, ctx, dp, dv, **ch)]


@dataclass(frozen=True)
class Outage(SensorFault):
    """No output at all while active (PX4 'off'). ``sensor`` picks the record type."""

    NAME = "outage"

    def transform(self, rec, elapsed_s, run, ctx):
        return []


@dataclass(frozen=True)
class Dropouts(SensorFault):
    """Intermittent output: each record lost with ``probability`` (PX4 'intermittent')."""

    probability: float = 0.3
    NAME = "dropouts"

    def validate(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError("dropouts probability must be within [0, 1]")

    def transform(self, rec, elapsed_s, run, ctx):
        return [] if run.rng.random() < self.probability else [rec]


@dataclass(frozen=True)
class Frozen(SensorFault):
    """Stuck output: the last value before the onset repeats with new time stamps (PX4 'stuck')."""

    NAME = "frozen"

    def on_inactive(self, rec, run, ctx):
        if run.onset_ns is None:
            run.held = rec
        return [rec]

    def transform(self, rec, elapsed_s, run, ctx):
        held = run.held
        if held is None:
            run.held = held = rec
        times = {"t_ns": rec.t_ns}
        if hasattr(rec, "arrival_t_ns"):
            times["arrival_t_ns"] = rec.arrival_t_ns
        if hasattr(rec, "frame_id"):
            times["frame_id"] = rec.frame_id
        return [replace(held, **times)]


@dataclass(frozen=True)
class Delayed(SensorFault):
    """Extra latency: records arrive ``delay_ms`` later (± ``jitter_ms``), capture time kept
    (PX4 'delayed'; for vision this is extra processing delay and jitter — results may then
    arrive out of order)."""

    delay_ms: float = 200.0
    jitter_ms: float = 0.0
    NAME = "delayed"

    def validate(self) -> None:
        if self.delay_ms < 0 or self.jitter_ms < 0:
            raise ValueError("delay_ms and jitter_ms must be >= 0")

    def transform(self, rec, elapsed_s, run, ctx):
        if not hasattr(rec, "arrival_t_ns"):
            return [rec]
        d = self.delay_ms + run.rng.standard_normal() * self.jitter_ms
        return [replace(rec, arrival_t_ns=rec.arrival_t_ns + int(max(d, 0.0) * 1e6))]


@dataclass(frozen=True)
class GnssLatency(Fault):
    """Mislabelled latency (ArduPilot SITL 'lag'): each fix carries the position and velocity of
    ``lag_ms`` earlier, but the stamps of now — the filter fuses stale data at the wrong time."""

    lag_ms: float = 300.0
    RECORD = GnssFix
    NAME = "gnss.latency"

    def apply(self, records, ctx):
        if self.lag_ms < 0:
            raise ValueError("lag_ms must be >= 0")
        fixes = [r for r in records if isinstance(r, GnssFix)]
        t = np.array([f.t_ns for f in fixes], dtype=np.int64)
        lag = int(self.lag_ms * 1e6)
        out = []
        for rec in records:
            if isinstance(rec, GnssFix) and self.window.active(rec.t_ns, ctx):
                k = int(np.searchsorted(t, rec.t_ns - lag, side="right")) - 1
                if k >= 0:  # the newest fix at least lag old, restamped as now
                    rec = replace(fixes[k], t_ns=rec.t_ns, arrival_t_ns=rec.arrival_t_ns)
            out.append(rec)
        return out


@dataclass(frozen=True)
class TimeJump(Fault):
    """The receiver clock jumps: stamps shifted by ``jump_ms`` from the onset on."""

    jump_ms: float = 1000.0
    RECORD = GnssFix
    NAME = "gnss.time_jump"

    def transform(self, rec, elapsed_s, run, ctx):
        j = int(self.jump_ms * 1e6)
        t = max(rec.t_ns + j, 0)
        return [replace(rec, t_ns=t, arrival_t_ns=max(rec.arrival_t_ns + j, t))]


@dataclass(frozen=True)
class SbasLoss(Fault):
    """SBAS corrections lost: accuracy falls back to stand-alone GPS (a slowly varying error of
    ``sigma_h_m``/``sigma_v_m`` appears), fix type 3D, ``sbas`` False, accuracies reported honestly."""

    sigma_h_m: float = 1.5
    sigma_v_m: float = 3.0
    tau_s: float = 120.0
    RECORD = GnssFix
    NAME = "gnss.sbas_loss"

    def transform(self, rec, elapsed_s, run, ctx):
        last_t, e = run.extra.get("state", (None, None))
        sig = np.array([self.sigma_h_m, self.sigma_h_m, self.sigma_v_m])
        if e is None:
            e = np.zeros(3)  # the error builds up from zero at the onset
        else:
            phi = math.exp(-(rec.t_ns - last_t) / NS / self.tau_s)
            e = phi * e + math.sqrt(1 - phi * phi) * sig * run.rng.standard_normal(3)
        run.extra["state"] = (rec.t_ns, e)
        return [_shift_fix(rec, ctx, e, fix_type=GnssFixType.FIX_3D, sbas=False,
                           h_acc_m=float(np.hypot(rec.h_acc_m, self.sigma_h_m)),
                           v_acc_m=float(np.hypot(rec.v_acc_m, self.sigma_v_m)))]


@dataclass(frozen=True)
class Jamming(Fault):
    """Jamming: noise grows linearly to ``max_sigma_m`` over ``ramp_s`` (accuracy reported grows,
    satellites fall), then the receiver loses the fix."""

    ramp_s: float = 10.0
    max_sigma_m: float = 30.0
    RECORD = GnssFix
    NAME = "gnss.jamming"

    def transform(self, rec, elapsed_s, run, ctx):
        if elapsed_s >= self.ramp_s:
            return []
        sigma = self.max_sigma_m * elapsed_s / self.ramp_s
        dp = run.rng.standard_normal(3) * sigma
        sats = max(int(round(rec.satellites * (1 - 0.7 * elapsed_s / self.ramp_s))), 4)
        return [_shift_fix(rec, ctx, dp, run.rng.standard_normal(3) * sigma * 0.05,
                           h_acc_m=float(np.hypot(rec.h_acc_m, sigma)),
                           v_acc_m=float(np.hypot(rec.v_acc_m, 1.5 * sigma)), satellites=sats)]


@dataclass(frozen=True)
class Spoofing(Fault):
    """Spoofing: a coherent, dynamically plausible pull-off — position offset
    ``a t^2 / 2`` and velocity offset ``a t`` with ``a = accel_inN_mps2``, up to ``max_offset_m``
    (then held); reported accuracy unchanged, so only consistency checks can see it."""

    accel_inN_mps2: tuple[float, float, float] = (0.0, 0.3, 0.0)
    max_offset_m: float = 200.0
    RECORD = GnssFix
    NAME = "gnss.spoofing"

    def transform(self, rec, elapsed_s, run, ctx):
        a = _vec(self.accel_inN_mps2, "accel_inN_mps2")
        na = float(np.linalg.norm(a))
        t_cap = math.sqrt(2 * self.max_offset_m / na) if na > 0 else 0.0
        t = min(elapsed_s, t_cap)
        dv = a * t if elapsed_s < t_cap else np.zeros(3)
        return [_shift_fix(rec, ctx, 0.5 * a * t * t, dv)]


# --- ILS ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IlsBias(Fault):
    """Localizer and/or glideslope DDM bias."""

    loc_ddm: float = 0.0
    gs_ddm: float = 0.0
    RECORD = IlsDeviation
    NAME = "ils.bias"

    def transform(self, rec, elapsed_s, run, ctx):
        return [replace(rec, loc_ddm=rec.loc_ddm + self.loc_ddm, gs_ddm=rec.gs_ddm + self.gs_ddm)]


@dataclass(frozen=True)
class IlsNoise(Fault):
    """Extra white DDM noise."""

    loc_sigma_ddm: float = 0.01
    gs_sigma_ddm: float = 0.01
    RECORD = IlsDeviation
    NAME = "ils.noise"

    def transform(self, rec, elapsed_s, run, ctx):
        n = run.rng.standard_normal(2)
        return [replace(rec, loc_ddm=rec.loc_ddm + n[0] * self.loc_sigma_ddm,
                        gs_ddm=rec.gs_ddm + n[1] * self.gs_sigma_ddm)]


@dataclass(frozen=True)
class BeamBends(Fault):
    """Beam bends (multipath): a DDM error varying with distance,
    ``amplitude * sin(2 pi d / wavelength_m)``, on the localizer and/or glideslope."""

    loc_amplitude_ddm: float = 0.0
    gs_amplitude_ddm: float = 0.02
    wavelength_m: float = 300.0
    RECORD = IlsDeviation
    NAME = "ils.beam_bends"

    def transform(self, rec, elapsed_s, run, ctx):
        if ctx.distance_of is None:
            raise ValueError("beam bends need FaultContext.distance_of")
        s = math.sin(2 * math.pi * ctx.distance_of(rec.t_ns) / self.wavelength_m)
        return [replace(rec, loc_ddm=rec.loc_ddm + self.loc_amplitude_ddm * s,
                        gs_ddm=rec.gs_ddm + self.gs_amplitude_ddm * s)]


@dataclass(frozen=True)
class IlsLoss(Fault):
    """Signal loss of one beam (``beam`` = localizer | glideslope). With the flag the receiver
    says so (``*_valid`` False); without it the output freezes at its last value while still
    claiming to be valid — the dangerous case."""

    beam: str = "glideslope"
    flagged: bool = True
    RECORD = IlsDeviation
    NAME = "ils.loss"

    def on_inactive(self, rec, run, ctx):
        if run.onset_ns is None:
            run.held = rec
        return [rec]

    def transform(self, rec, elapsed_s, run, ctx):
        if self.beam not in ("localizer", "glideslope"):
            raise ValueError("ils.loss beam must be 'localizer' or 'glideslope'")
        held = run.held if run.held is not None else rec
        if self.beam == "localizer":
            return [replace(rec, loc_valid=False) if self.flagged else
                    replace(rec, loc_ddm=held.loc_ddm)]
        return [replace(rec, gs_valid=False) if self.flagged else replace(rec, gs_ddm=held.gs_ddm)]


@dataclass(frozen=True)
class FalseGlideslope(Fault):
    """A false glide-slope lobe: the receiver is on the false path at ``lobe_factor`` (k) times
    the path angle theta.

    Physics: the glide-slope DDM is periodic in elevation; besides the path at theta it has
    false nulls near multiples k theta, with about the same angular sensitivity
    ``S = 0.0875 / (0.12 theta)`` DDM/rad and the sense reversed on the even ones (fly-up
    above the false path). Near the false path the receiver therefore reads a small, plausible
    DDM ``sense_k S (e - k theta)``: nothing flags it and it is not saturated. (Reading the
    deviation from k theta with the true path's linear law at an aircraft on the true path, as
    this model once did, gives ``S (1 - k) theta`` = 0.73 DDM for k = 2: always at the 0.4
    saturation, a bad value every filter rejects, i.e. a flagged loss, not a false lobe.)

    The simulated aircraft flies the true path (its truth cannot move to k theta), so the fault
    gives what the receiver indicates for the same angular deviation from the false path:
    with ``dev = ddm / S`` the deviation from the true path, the output is
    ``sense_k S dev = sense_k ddm`` (the receiver's own noise and bias included). For an even
    lobe (the default, 2) the deviation is mirrored about the path: the indicated deviation is
    the opposite of the true one, an error of twice the aircraft's deviation, never larger than
    a plausible DDM; an odd lobe indicates like the true path (its danger is the aircraft's
    position, which the simulator's truth cannot show). ``glide_path_deg`` only names the
    installation's path angle (checked, kept for the files that give it): the mirrored DDM
    does not depend on it."""

    glide_path_deg: float = 3.0
    lobe_factor: float = 2.0
    RECORD = IlsDeviation
    NAME = "ils.false_lobe"

    def validate(self) -> None:
        if not (math.isfinite(self.lobe_factor) and self.lobe_factor >= 2
                and abs(self.lobe_factor - round(self.lobe_factor)) < 1e-9):
            raise ValueError("ils.false_lobe lobe_factor must be an integer >= 2")
        if not (math.isfinite(self.glide_path_deg) and 0.0 < self.glide_path_deg < 10.0):
            raise ValueError("ils.false_lobe glide_path_deg must be within (0, 10)")

    def transform(self, rec, elapsed_s, run, ctx):
        sense = -1.0 if round(self.lobe_factor) % 2 == 0 else 1.0
        return [replace(rec, gs_ddm=sense * rec.gs_ddm)]


# --- barometer ---------------------------------------------------------------------------------
def _baro_offset(rec: BaroSample, dh_m: float, ctx: FaultContext) -> BaroSample:
    alt = float(atmosphere.altitude_m(rec.pressure_pa, ctx.qnh_hpa * 100.0))
    return replace(rec, pressure_pa=float(atmosphere.pressure_pa(alt + dh_m, ctx.qnh_hpa * 100.0)))


@dataclass(frozen=True)
class BaroStep(Fault):
    """Step of ``offset_m`` in the barometric altitude."""

    offset_m: float = 10.0
    RECORD = BaroSample
    NAME = "baro.step"

    def transform(self, rec, elapsed_s, run, ctx):
        return [_baro_offset(rec, self.offset_m, ctx)]


@dataclass(frozen=True)
class BaroDrift(Fault):
    """Drift of ``rate_mps`` in the barometric altitude since the onset."""

    rate_mps: float = 0.2
    RECORD = BaroSample
    NAME = "baro.drift"

    def transform(self, rec, elapsed_s, run, ctx):
        return [_baro_offset(rec, self.rate_mps * elapsed_s, ctx)]


@dataclass(frozen=True)
class BaroWrongQnh(Fault):
    """The aircraft was given a QNH ``error_hpa`` wrong: the pressure it converts reads as if the
    sea-level pressure were ``qnh + error`` (about 8.3 m per hPa near the ground)."""

    error_hpa: float = 3.0
    RECORD = BaroSample
    NAME = "baro.wrong_qnh"

    def transform(self, rec, elapsed_s, run, ctx):
        # altitude the consumer computes with qnh + error, expressed as pressure at its qnh
        alt_wrong = float(atmosphere.altitude_m(rec.pressure_pa, (ctx.qnh_hpa + self.error_hpa) * 100))
        return [replace(rec, pressure_pa=float(atmosphere.pressure_pa(alt_wrong, ctx.qnh_hpa * 100)))]


# --- vision --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FalseDetections(Fault):
    """False detections: with ``probability`` per frame the fix is replaced by a confident but
    wrong one (as when the aiming-point blocks are matched as the threshold bars): the pose is
    displaced by ``offset_m``, mostly along the runway surface, and rotated by ``rotation_deg``;
    the key features are scattered by 20 px; the reported covariances stay those of the true
    detection, so only consistency checks can reject it."""

    probability: float = 0.05
    offset_m: float = 150.0
    rotation_deg: float = 2.0
    RECORD = VisionFix
    NAME = "vision.false_detections"

    def transform(self, rec, elapsed_s, run, ctx):
        if run.rng.random() >= self.probability:
            return [rec]
        d = run.rng.standard_normal(3)
        d[1] *= 0.1  # mostly along the runway surface
        d = d / np.linalg.norm(d) * self.offset_m
        w = run.rng.standard_normal(3)
        w = w / np.linalg.norm(w) * math.radians(self.rotation_deg)
        R = R_from_quat_wxyz(rec.q_CtoR_wxyz) @ so3_exp(w)
        return [replace(rec, p_CinR_m=rec.p_CinR_m + d, q_CtoR_wxyz=quat_wxyz_from_R(R),
                        uv_key_px=rec.uv_key_px + run.rng.standard_normal((3, 2)) * 20.0)]


# --- any sensor: PX4 'garbage' and 'slow' ---------------------------------------------------------
@dataclass(frozen=True)
class Garbage(SensorFault):
    """Garbage output (PX4 'garbage'): values replaced by random ones of plausible range."""

    NAME = "garbage"

    def transform(self, rec, elapsed_s, run, ctx):
        g = run.rng
        if isinstance(rec, GnssFix):
            return [_shift_fix(rec, ctx, g.uniform(-5000, 5000, 3), g.uniform(-50, 50, 3))]
        if isinstance(rec, BaroSample):
            return [replace(rec, pressure_pa=float(g.uniform(70e3, 105e3)))]
        if isinstance(rec, IlsDeviation):
            return [replace(rec, loc_ddm=float(g.uniform(-0.4, 0.4)), gs_ddm=float(g.uniform(-0.4, 0.4)))]
        if isinstance(rec, ImuSample):
            return [replace(rec, f_BinB_mps2=g.uniform(-160, 160, 3), omega_BinB_radps=g.uniform(-35, 35, 3))]
        if isinstance(rec, VisionFix):
            return [replace(rec, p_CinR_m=g.uniform(-3000, 3000, 3), uv_key_px=g.uniform(-2000, 4000, (3, 2)))]
        return [rec]


@dataclass(frozen=True)
class Slow(SensorFault):
    """Slow output (PX4 'slow'): only every ``keep_every``-th record passes."""

    keep_every: int = 5
    NAME = "slow"

    def validate(self) -> None:
        if self.keep_every < 1:
            raise ValueError("keep_every must be >= 1")

    def transform(self, rec, elapsed_s, run, ctx):
        n = run.extra.get("n", 0)
        run.extra["n"] = n + 1
        return [rec] if n % self.keep_every == 0 else []


#: sensor name -> record types it covers
SENSORS: dict[str, tuple[type[Record], ...]] = {
    "gnss": (GnssFix,), "baro": (BaroSample,), "ils": (IlsDeviation,), "imu": (ImuSample,),
    "vision": (VisionFix,), "camera": (VisionFix, CameraExposure),
}


#: every fault type by its file name (``type = "gnss.step"``)
FAULT_TYPES: dict[str, type[Fault]] = {
    cls.NAME: cls for cls in (
        GnssStep, GnssRamp, GnssNoise, GnssLatency, TimeJump, SbasLoss, Jamming, Spoofing,
        IlsBias, IlsNoise, BeamBends, IlsLoss, FalseGlideslope,
        BaroStep, BaroDrift, BaroWrongQnh, FalseDetections,
        Outage, Dropouts, Frozen, Delayed, Garbage, Slow,
    )
}
