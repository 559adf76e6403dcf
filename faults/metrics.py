"""Per-run metrics of a faulted approach: errors per distance bin, integrity, detection times.

Definitions (one approach = one run; an *epoch* is one integrity status of the monitor; the
errors of an epoch are those of the state estimate at the same time against the truth):

* **errors per bin**: estimate - truth of the body origin per true distance bin (the bins of
  ``fusion.evaluation``: altitude ``-Y_R``, lateral ``X_R``, longitudinal ``Z_R`` in m, yaw,
  pitch, roll in degrees). A run keeps per bin and axis the sample count, mean and population
  standard deviation, so bins of many runs pool exactly (:func:`pool_bins`).
* **horizontal / vertical error**: ``|dp_N[0:2]|`` and ``|dp_N[2]|`` of the body position in
  the runway's NED frame N, m; compared with the horizontal / vertical protection levels.
* **onset**: the first capture time at which a fault's window is active on a record the fault
  changes (what ``Fault.apply`` uses); the run's onset is the earliest over its faults. A run
  without faults has none.
* **alert**: an ``alert`` event of the monitor. A **false alarm** is an alert raised before
  the onset (any alert in a run without faults). A **false detection** is a ``fault_detected``
  or ``sensor_excluded`` event before the onset.
* **faulted sensors**: the monitor's sensors (``fusion.integrity.SENSOR_RECORDS``) whose
  records the faults change. A **wrong exclusion** is a ``sensor_excluded`` event at or after
  the onset for a sensor that is not faulted.
* **loss-only**: every fault of the run only withholds data or flags it invalid (``outage``,
  ``dropouts``, ``slow``, a flagged ``ils.loss``): nothing misleading reaches the filter, so
  there is nothing for the monitor to detect (the loss shows in availability and errors).
* **detected**: a ``fault_detected``, ``sensor_excluded`` or ``alert`` event at or after the
  onset; **pre-excluded**: every faulted sensor was already excluded before the onset (a false
  detection then took the faulty sensor out); a **missed detection** is a faulted run, not
  loss-only, that was neither detected nor pre-excluded.
* **time to detect / exclude / alert**: seconds from the onset to the first such event at or
  after it.
* **misleading information (HMI)**: an epoch that is available, not alerting, and whose error
  exceeds its protection level on an axis (``hmi_epochs``); ``hmi_al_epochs`` counts the
  stricter aviation case where the error also exceeds the alert limit.
* **availability**: the fraction of epochs the monitor declares available (its protection
  levels within the alert limits, no alert).
* **error / PL ratio**: the largest ``error / PL`` per axis over the epochs (below 1 when the
  protection levels bounded every error).
* **Stanford counts** per axis: every epoch in one region — ``nominal`` (error <= PL <= AL),
  ``mi`` (PL < error <= AL, available), ``hmi`` (error > AL, PL <= AL), ``unavailable``
  (PL > AL), ``alerted`` (an alert was on) — and a 2-D histogram of (error, PL) on the fixed
  grid :data:`STANFORD_EDGES_M` that sums over runs.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from datasets.records import Record, Truth
from faults.models import NS, Dropouts, Fault, FaultContext, IlsLoss, Outage, Slow
from fusion import evaluation
from fusion.integrity import SENSOR_RECORDS
from fusion.outputs import IntegrityEvent, IntegrityStatus, StateEstimate

#: the axes of the errors per bin (order of ``fusion.evaluation.AXES``)
BIN_AXES = evaluation.AXES
#: distance bins, m before the threshold
BINS_M = evaluation.DISTANCE_BINS_M
#: Stanford-diagram grid of error and protection level (both axes), m; the last cell also holds
#: everything beyond it
STANFORD_EDGES_M = np.linspace(0.0, 60.0, 601)
#: integrity axes: horizontal and vertical
INTEGRITY_AXES = ("h", "v")
#: Stanford regions, in the order they are counted
REGIONS = ("nominal", "mi", "hmi", "unavailable", "alerted")
#: monitor events that count as detecting a fault
DETECTION_KINDS = ("fault_detected", "sensor_excluded", "alert")


@dataclass(frozen=True)
class Epochs:
    """Integrity epochs of one run, as arrays of equal length n.

    Attributes:
        t_ns: epoch times (capture-time clock of the run).
        error_h_m, error_v_m: horizontal and vertical position error, m.
        hpl_m, vpl_m: protection levels, m; hal_m, val_m: alert limits, m.
        available: the monitor's availability flag; alert: an alert is on.
    """

    t_ns: np.ndarray
    error_h_m: np.ndarray
    error_v_m: np.ndarray
    hpl_m: np.ndarray
    vpl_m: np.ndarray
    hal_m: np.ndarray
    val_m: np.ndarray
    available: np.ndarray
    alert: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        for name in ("error_h_m", "error_v_m", "hpl_m", "vpl_m", "hal_m", "val_m", "available", "alert"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Epochs.{name} has {len(getattr(self, name))} values, t_ns {n}")

    @classmethod
    def empty(cls) -> "Epochs":
        z = np.zeros(0)
        b = np.zeros(0, bool)
        return cls(np.zeros(0, np.int64), z, z, z, z, z, z, b, b)

    def axis(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(error, PL, AL)`` of ``"h"`` or ``"v"``."""
        if name == "h":
            return self.error_h_m, self.hpl_m, self.hal_m
        if name == "v":
            return self.error_v_m, self.vpl_m, self.val_m
        raise ValueError(f"integrity axis must be 'h' or 'v', got {name!r}")


@dataclass(frozen=True)
class Event:
    """A monitor event reduced to what the metrics need."""

    t_ns: int
    kind: str
    sensor: str = ""

    @classmethod
    def of(cls, event: IntegrityEvent) -> "Event":
        return cls(int(event.t_ns), str(event.kind), str(event.sensor))


def fault_onset_ns(records: Sequence[Record], faults: Sequence[Fault], ctx: FaultContext) -> int | None:
    """Earliest capture time at which a fault's window is active on a record it changes."""
    onsets = []
    for f in faults:
        kinds = f.kinds()
        for rec in sorted((r for r in records if isinstance(r, kinds)), key=lambda r: r.t_ns):
            if f.window.active(rec.t_ns, ctx):
                onsets.append(rec.t_ns)
                break
    return min(onsets) if onsets else None


@dataclass(frozen=True)
class StateErrors:
    """Errors of the state estimates that have a truth record at their time (n of them).

    Attributes:
        t_ns: estimate times.
        distance_m: true distance to the threshold ``-Z_R``, m.
        err: (n, 6) errors as ``fusion.evaluation.errors`` (altitude, lateral, longitudinal in
            m; yaw, pitch, roll in degrees).
        dp_N_m: (n, 3) position error in N, m.
    """

    t_ns: np.ndarray
    distance_m: np.ndarray
    err: np.ndarray
    dp_N_m: np.ndarray

    def by_time(self) -> dict[int, np.ndarray]:
        """``t_ns -> dp_N_m``."""
        return {int(t): d for t, d in zip(self.t_ns, self.dp_N_m)}


def _ypr_deg(q_wxyz: np.ndarray) -> np.ndarray:
    """(n, 3) yaw, pitch, roll (degrees, aerospace ZYX) of (n, 4) quaternions (w, x, y, z)."""
    if not len(q_wxyz):
        return np.zeros((0, 3))
    return np.degrees(Rotation.from_quat(q_wxyz[:, [1, 2, 3, 0]]).as_euler("ZYX"))


def state_errors(estimates: Iterable[StateEstimate], truth: Mapping[int, Truth],
                 R_NtoR: np.ndarray) -> StateErrors:
    """The errors of ``fusion.evaluation.errors`` (same definitions, same order), computed for
    all estimates at once, plus the position errors in N."""
    pairs = [(e, truth[e.t_ns]) for e in estimates if e.t_ns in truth]
    if not pairs:
        z = np.zeros(0)
        return StateErrors(np.zeros(0, np.int64), z, np.zeros((0, 6)), np.zeros((0, 3)))
    p_est = np.array([e.p_BinN_m for e, _ in pairs], float)
    p_tru = np.array([t.p_BinN_m for _, t in pairs], float)
    R = np.asarray(R_NtoR, float)
    d_R = (p_est - p_tru) @ R.T
    da = _ypr_deg(np.array([e.q_BtoN_wxyz for e, _ in pairs], float)) - _ypr_deg(
        np.array([t.q_BtoN_wxyz for _, t in pairs], float))
    da = (da + 180.0) % 360.0 - 180.0
    err = np.column_stack([-d_R[:, 1], d_R[:, 0], d_R[:, 2], da])
    return StateErrors(np.array([e.t_ns for e, _ in pairs], np.int64), -(p_tru @ R.T)[:, 2], err,
                       p_est - p_tru)


def epochs_from(statuses: Sequence[IntegrityStatus], dp_N_by_t: Mapping[int, np.ndarray]) -> Epochs:
    """Join integrity statuses (``t_ns, hpl_m, vpl_m, hal_m, val_m, available, alert``) with the
    position error at the same time; statuses with no error at their time are left out."""
    rows = [(s, dp_N_by_t[s.t_ns]) for s in statuses if s.t_ns in dp_N_by_t]
    if not rows:
        return Epochs.empty()
    dp = np.array([d for _, d in rows])
    f = lambda name: np.array([float(getattr(s, name)) for s, _ in rows])  # noqa: E731
    return Epochs(
        t_ns=np.array([s.t_ns for s, _ in rows], np.int64),
        error_h_m=np.linalg.norm(dp[:, :2], axis=1), error_v_m=np.abs(dp[:, 2]),
        hpl_m=f("hpl_m"), vpl_m=f("vpl_m"), hal_m=f("hal_m"), val_m=f("val_m"),
        available=np.array([bool(s.available) for s, _ in rows]),
        alert=np.array([bool(s.alert) for s, _ in rows]),
    )


def regions(error: np.ndarray, pl: np.ndarray, al: np.ndarray, alert: np.ndarray) -> np.ndarray:
    """Stanford region index (into :data:`REGIONS`) of every epoch of one axis."""
    out = np.full(len(error), REGIONS.index("nominal"), int)
    with np.errstate(invalid="ignore"):
        unavailable = ~(pl <= al)  # NaN protection levels are unavailable too
        out[(error > pl) & ~unavailable] = REGIONS.index("mi")
        out[(error > al) & ~unavailable] = REGIONS.index("hmi")
    out[unavailable] = REGIONS.index("unavailable")
    out[alert] = REGIONS.index("alerted")
    return out


def stanford_histogram(error: np.ndarray, pl: np.ndarray) -> list[tuple[int, int, int]]:
    """Sparse 2-D histogram ``[(i_error, i_pl, count)]`` on :data:`STANFORD_EDGES_M` (values
    beyond the grid, and protection levels that could not be computed (NaN), in the last cell;
    non-finite errors left out)."""
    pl = np.where(np.isnan(pl), np.inf, pl)  # not computable: unbounded, the top row
    ok = np.isfinite(error)
    n = len(STANFORD_EDGES_M) - 1
    i = np.clip(np.searchsorted(STANFORD_EDGES_M, error[ok], side="right") - 1, 0, n - 1)
    j = np.clip(np.searchsorted(STANFORD_EDGES_M, pl[ok], side="right") - 1, 0, n - 1)
    cells, counts = np.unique(i * n + j, return_counts=True)
    return [(int(c // n), int(c % n), int(k)) for c, k in zip(cells, counts)]


def dense_histogram(sparse: Iterable[tuple[int, int, int]]) -> np.ndarray:
    """The dense (error, PL) count array of sparse histograms (summed)."""
    n = len(STANFORD_EDGES_M) - 1
    h = np.zeros((n, n), np.int64)
    for i, j, k in sparse:
        h[i, j] += k
    return h


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def bin_columns(dist_m: np.ndarray, err: np.ndarray) -> dict[str, Any]:
    """Per bin ``bin_<lo>_<hi>_samples`` and per axis ``..._<axis>_mean`` / ``..._std``
    (population standard deviation; None when the bin is empty)."""
    out: dict[str, Any] = {}
    for lo, hi in BINS_M:
        key = f"bin_{int(lo)}_{int(hi)}"
        sel = (dist_m >= lo) & (dist_m < hi)
        out[f"{key}_samples"] = int(sel.sum())
        for k, axis in enumerate(BIN_AXES):
            x = err[sel, k]
            out[f"{key}_{axis}_mean"] = float(x.mean()) if len(x) else None
            out[f"{key}_{axis}_std"] = float(x.std()) if len(x) else None
    return out


def pool_bins(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Errors per bin over many runs, from their :func:`bin_columns`: the pooled bias (mean)
    and standard deviation of all samples, in the layout of ``fusion.evaluation.distance_bins``
    (``bin_m``, ``samples``, per axis ``{bias, std}``)."""
    out = []
    for lo, hi in BINS_M:
        key = f"bin_{int(lo)}_{int(hi)}"
        ns = [(r, int(r.get(f"{key}_samples") or 0)) for r in rows]
        ns = [(r, n) for r, n in ns if n > 0]
        total = sum(n for _, n in ns)
        row: dict[str, Any] = {"bin_m": [lo, hi], "samples": total}
        for axis in BIN_AXES:
            if total == 0:
                row[axis] = {"bias": None, "std": None}
                continue
            m = [float(r[f"{key}_{axis}_mean"]) for r, _ in ns]
            s = [float(r[f"{key}_{axis}_std"]) for r, _ in ns]
            w = np.array([n for _, n in ns], float)
            mean = float(np.dot(w, m) / total)
            second = float(np.dot(w, np.square(s) + np.square(m)) / total)
            row[axis] = {"bias": mean, "std": math.sqrt(max(second - mean * mean, 0.0))}
        out.append(row)
    return out


def is_loss_fault(fault: Fault) -> bool:
    """True for faults that only withhold records or flag them invalid."""
    return isinstance(fault, (Outage, Dropouts, Slow)) or (isinstance(fault, IlsLoss) and fault.flagged)


def faulted_sensors(faults: Sequence[Fault]) -> tuple[str, ...]:
    """The monitor's sensors whose records ``faults`` change (IMU faults have none)."""
    kinds = [k for f in faults for k in f.kinds()]
    return tuple(s for s, recs in SENSOR_RECORDS.items() if any(issubclass(k, recs) for k in kinds))


def run_metrics(dist_m: np.ndarray, err: np.ndarray, dp_N: np.ndarray, epochs: Epochs,
                events: Sequence[Event], onset_ns: int | None, t0_ns: int,
                onset_distance_m: float | None = None, faulted: Sequence[str] = (),
                loss_only: bool = False) -> tuple[dict[str, Any], dict[str, list]]:
    """The metrics of one run: ``(columns of its result row, Stanford histograms per axis)``.

    Args:
        dist_m, err: true distance (n,) and errors (n, 6) of the state estimates
            (``fusion.evaluation.errors``).
        dp_N: position errors (n, 3) of the same estimates in N, m.
        epochs: the integrity epochs; events: the monitor's events.
        onset_ns: the fault onset (None: no fault); t0_ns: start of the run.
        onset_distance_m: distance to the threshold at the onset.
        faulted: the faulted sensors (:func:`faulted_sensors`).
        loss_only: every fault is a loss fault (:func:`is_loss_fault`).
    """
    row: dict[str, Any] = {
        "faulted": onset_ns is not None,
        "onset_s": None if onset_ns is None else (onset_ns - t0_ns) / NS,
        "onset_distance_m": _num(onset_distance_m),
        "estimates": int(len(dist_m)),
    }
    row.update(bin_columns(dist_m, err))
    dp = np.asarray(dp_N, float).reshape(-1, 3)
    row["max_error_h_m"] = float(np.linalg.norm(dp[:, :2], axis=1).max()) if len(dp) else None
    row["max_error_v_m"] = float(np.abs(dp[:, 2]).max()) if len(dp) else None

    n = len(epochs.t_ns)
    row["epochs"] = n
    row["availability"] = float(np.mean(epochs.available & ~epochs.alert)) if n else None
    hists: dict[str, list] = {}
    mi_any = np.zeros(n, bool)
    hmi_al_any = np.zeros(n, bool)
    usable = epochs.available & ~epochs.alert
    for ax in INTEGRITY_AXES:
        e, pl, al = epochs.axis(ax)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(pl > 0, e / pl, np.inf)
            over_pl = usable & (e > pl)
            over_al = usable & (e > al)
        finite = ratio[np.isfinite(ratio)]
        row[f"max_ratio_{ax}"] = float(finite.max()) if len(finite) else None
        row["hal_m" if ax == "h" else "val_m"] = float(al[0]) if n else None
        reg = regions(e, pl, al, epochs.alert)
        for k, name in enumerate(REGIONS):
            row[f"stanford_{ax}_{name}"] = int(np.sum(reg == k))
        row[f"hmi_{ax}_epochs"] = int(over_pl.sum())
        mi_any |= over_pl
        hmi_al_any |= over_al
        hists[ax] = stanford_histogram(e, pl)
    row["hmi_epochs"] = int(mi_any.sum())
    row["hmi_al_epochs"] = int(hmi_al_any.sum())
    row["hmi"] = bool(mi_any.any())

    def first_after(kinds: Sequence[str]) -> float | None:
        if onset_ns is None:
            return None
        ts = [ev.t_ns for ev in events if ev.kind in kinds and ev.t_ns >= onset_ns]
        return (min(ts) - onset_ns) / NS if ts else None

    before = [ev for ev in events if onset_ns is None or ev.t_ns < onset_ns]
    row["alerts"] = sum(1 for ev in events if ev.kind == "alert")
    row["false_alarms"] = sum(1 for ev in before if ev.kind == "alert")
    row["false_detections"] = sum(1 for ev in before
                                  if ev.kind in ("fault_detected", "sensor_excluded"))
    row["detections"] = sum(1 for ev in events if ev.kind == "fault_detected")
    row["excluded_sensors"] = ";".join(sorted({ev.sensor for ev in events
                                               if ev.kind == "sensor_excluded" and ev.sensor}))
    row["time_to_detect_s"] = first_after(("fault_detected",))
    row["time_to_exclude_s"] = first_after(("sensor_excluded",))
    row["time_to_alert_s"] = first_after(("alert",))
    detected = first_after(DETECTION_KINDS) is not None
    excluded_before = {ev.sensor for ev in before if ev.kind == "sensor_excluded"}
    pre_excluded = onset_ns is not None and bool(faulted) and set(faulted) <= excluded_before
    row["faulted_sensors"] = ";".join(faulted)
    row["wrong_exclusions"] = sum(1 for ev in events if ev.kind == "sensor_excluded"
                                  and onset_ns is not None and ev.t_ns >= onset_ns
                                  and ev.sensor not in faulted)
    row["loss_only"] = onset_ns is not None and loss_only
    row["detected"] = detected
    row["pre_excluded"] = pre_excluded
    row["missed_detection"] = (onset_ns is not None and not loss_only and not detected
                               and not pre_excluded)
    return row, hists
