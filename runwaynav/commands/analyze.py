"""``runwaynav analyze``: post-flight analysis of a log, an HTML report and the result MCAP.

    runwaynav analyze LOG [--out DIR] [--faults SCENARIO] [--config fusion.toml]
                          [--runway NAME|FILE] [--gnss-latency-ms MS] [--no-ekf]
                          [--integrity] [--integrity-config integrity.toml]
                          [--video FILE [--camera NAME|FILE] [--marker NAME|FILE]
                           [--video-offset-ms MS] [--video-first-seq N] [--vision-latency-ms MS]]

Runs the navigation filter (and the EKF baseline) over the log as ``runwaynav replay`` does
(the same log defaults: IMU noise, GNSS latency, barometric reference, stand-in site runway) and
writes into ``DIR`` (default ``analysis``):

* ``report.html``: one self-contained page (plots embedded) — ``docs/analyze.md`` lists what it
  shows;
* ``summary.json``: every number of the report;
* ``result.mcap``: the filter's outputs for Foxglove (``runwaynav replay``'s channels, plus
  ``/integrity/status`` and ``/integrity/events`` with ``--integrity``), and beside them the
  autopilot's estimates and the GNSS fixes in N as ``/reference/<source>/pose`` (``ekf1``,
  ``ahr2``, ``gnss``, ...).

**Agreement with the autopilot.** Our current state (``StateEstimate``, position of the IMU in
N) is interpolated to the times of the autopilot's own navigation estimate, converted into the
same N frame (``datasets.geodesy``): ArduPilot's EKF (``XKF1``/``NKF1`` relative to the EKF
origin ORGN, legacy ``EKF1`` relative to home, CMD 0), else ``POS`` / ``GLOBAL_POSITION_INT``.
A simulated log (``runwaynav simulate``) without autopilot estimates is compared with its truth.
Horizontal and vertical differences are summarised (median, p95, max) over the *comparison
window*: from our initialisation to the end of the log, or to the first IMU sample at the
sensor's full scale (a tumble: neither estimate is meaningful after it), whichever is first.

**Faults** (``--faults``): the ``[[fault]]`` tables of a file (a fault scenario or a simulation
scenario; windows in seconds since the log's start, distances along the runway frame) are
injected into the recorded data (``faults.apply_faults``); the report compares the faulted run
with the unfaulted one (position differences, fused/rejected counts, integrity exclusions).

**A recorded video** (``--video``, :mod:`runwaynav.video_analysis`): its frames are put on the
log's clock (the log's camera triggers, else ``--video-offset-ms``), run through the marker
detector, and the fixes fused at their capture times with the log's other sensors; the report
adds the clock offset, the pairing counts, the vision errors against the fused solution per
distance bin and detection overlays.

**Sparse or missing streams.** An IMU slower than ``MIN_IMU_RATE_HZ`` (or none) cannot
propagate a state: no filter runs, the report says so and falls back to what the log still
gives (GNSS positions against the autopilot's estimate).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: the autopilot estimate used as the reference, in order of preference
REFERENCE_SOURCES = ("XKF1", "NKF1", "EKF1", "LOCAL_POSITION_NED", "POS", "GLOBAL_POSITION_INT")
#: estimates relative to the EKF origin (ORGN / GPS_GLOBAL_ORIGIN) and to home (legacy EKF)
_ORIGIN_RELATIVE = ("XKF1", "NKF1", "LOCAL_POSITION_NED")
_HOME_RELATIVE = ("EKF1",)
#: our track is interpolated only across gaps shorter than this, s
MAX_INTERP_GAP_S = 0.5


def register(sub) -> None:
    from runwaynav.commands.replay import add_integrity_arguments, add_log_arguments

    a = sub.add_parser("analyze", help="post-flight analysis of a log: HTML report, result MCAP")
    a.add_argument("log", help="log file (DataFlash .bin, .tlog, or MCAP)")
    a.add_argument("--out", default="analysis", help="output folder (default: ./analysis)")
    a.add_argument("--faults", default=None,
                   help="fault scenario (built-in name or TOML file with [[fault]] tables) to "
                        "inject into the recorded data")
    a.add_argument("--config", default=None, help="fusion options TOML")
    a.add_argument("--no-ekf", action="store_true", help="do not run the EKF baseline")
    add_log_arguments(a)
    add_integrity_arguments(a)
    from runwaynav.video_analysis import add_video_arguments
    add_video_arguments(a)
    a.set_defaults(func=run)


# --------------------------------------------------------------------------------------------
# tracks and differences
# --------------------------------------------------------------------------------------------
@dataclass
class Track:
    """Positions in N over time: ``t_s`` (n,), ``p_inN_m`` (n, 3)."""

    name: str
    t_s: np.ndarray
    p_inN_m: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


def state_track(outputs: Sequence[Any], name: str) -> Track:
    """The filter's current-state positions (``StateEstimate.p_BinN_m``)."""
    from fusion.outputs import StateEstimate

    st = [o for o in outputs if isinstance(o, StateEstimate)]
    t = np.array([o.t_ns for o in st], float) / 1e9
    p = np.array([o.p_BinN_m for o in st], float).reshape(-1, 3)
    return Track(name, t, p)


def gnss_track(records: Sequence[Any], frame) -> Track:
    """The GNSS fixes (antenna position at capture time) in N."""
    from datasets.records import GnssFix, GnssFixType

    fixes = sorted((r for r in records if isinstance(r, GnssFix)
                    and r.fix_type >= GnssFixType.FIX_3D), key=lambda r: r.t_ns)
    if not fixes:
        return Track("GNSS", np.zeros(0), np.zeros((0, 3)))
    p = frame.geodetic_to_ned([f.lat_deg for f in fixes], [f.lon_deg for f in fixes],
                              [f.height_m for f in fixes])
    return Track("GNSS", np.array([f.t_ns for f in fixes], float) / 1e9, np.asarray(p).reshape(-1, 3))


def truth_track(records: Sequence[Any]) -> Track:
    """The simulator's truth (``Truth.p_BinN_m``), when the log has it."""
    from datasets.records import Truth

    tr = sorted((r for r in records if isinstance(r, Truth)), key=lambda r: r.t_ns)
    return Track("truth", np.array([r.t_ns for r in tr], float) / 1e9,
                 np.array([r.p_BinN_m for r in tr], float).reshape(-1, 3))


def _llh(text: str | None) -> tuple[float, float, float] | None:
    if not text:
        return None
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        return None
    return v if len(v) == 3 and all(math.isfinite(x) for x in v) else None  # type: ignore[return-value]


def autopilot_tracks(records: Sequence[Any], frame, metadata: Mapping[str, str]) -> dict[str, Track]:
    """Each autopilot estimate source with positions, in N.

    Geodetic positions (``POS``, ``AHR2``, ...) are AMSL heights: with the metadata's
    ``gnss_geoid_undulation_m`` they are made ellipsoidal like the fixes. Positions relative to
    the EKF origin or to home are converted through that point (``autopilot_origin`` /
    ``autopilot_home`` in the metadata, ``lat,lon,alt AMSL``).
    """
    from datasets.geodesy import LocalFrame
    from datasets.records import AutopilotEstimate

    try:
        und = float(metadata.get("gnss_geoid_undulation_m", "0"))
    except ValueError:
        und = 0.0
    refs = {}
    for key in ("origin", "home"):
        llh = _llh(metadata.get(f"autopilot_{key}"))
        if llh is not None:
            refs[key] = LocalFrame(llh[0], llh[1], llh[2] + und)
    by_source: dict[str, list[Any]] = {}
    for r in records:
        if isinstance(r, AutopilotEstimate):
            by_source.setdefault(r.source, []).append(r)
    out: dict[str, Track] = {}
    for source, est in sorted(by_source.items()):
        est.sort(key=lambda r: r.t_ns)
        t = np.array([r.t_ns for r in est], float) / 1e9
        lat = np.array([r.lat_deg for r in est], float)
        lon = np.array([r.lon_deg for r in est], float)
        h = np.array([r.height_m for r in est], float) + und
        rel = np.array([r.p_BinO_m for r in est], float).reshape(-1, 3)
        ref = refs.get("origin") if source in _ORIGIN_RELATIVE else (
            refs.get("home") if source in _HOME_RELATIVE else None)
        if ref is not None:  # relative positions: through the origin / home
            ok = np.all(np.isfinite(rel), axis=1)
            if ok.any():
                la, lo, hh = ref.ned_to_geodetic(rel[ok])
                lat, lon, h = lat.copy(), lon.copy(), h.copy()
                lat[ok], lon[ok], h[ok] = la, lo, hh
        ok = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(h)
        if ok.sum() < 2:
            continue
        p = np.asarray(frame.geodetic_to_ned(lat[ok], lon[ok], h[ok])).reshape(-1, 3)
        out[source] = Track(source, t[ok], p)
    return out


def reference_track(tracks: Mapping[str, Track]) -> Track | None:
    """The autopilot's main navigation estimate (:data:`REFERENCE_SOURCES` order)."""
    for s in REFERENCE_SOURCES:
        if s in tracks:
            return tracks[s]
    return None


def interpolate(track: Track, t_s: np.ndarray) -> np.ndarray:
    """``track`` at times ``t_s`` (NaN outside it and across gaps > MAX_INTERP_GAP_S)."""
    out = np.full((len(t_s), 3), np.nan)
    if len(track) < 2:
        return out
    for k in range(3):
        out[:, k] = np.interp(t_s, track.t_s, track.p_inN_m[:, k])
    i = np.searchsorted(track.t_s, t_s)
    inside = (i > 0) & (i < len(track))
    ic = np.clip(i, 1, len(track) - 1)
    gap = track.t_s[ic] - track.t_s[ic - 1]
    exact = np.isin(t_s, track.t_s)
    bad = ~((inside & (gap <= MAX_INTERP_GAP_S)) | exact)
    out[bad] = np.nan
    return out


@dataclass
class Differences:
    """``estimate - reference`` at the reference's times: horizontal norm and vertical (up)."""

    t_s: np.ndarray
    horizontal_m: np.ndarray
    vertical_m: np.ndarray  # up positive: estimate above the reference


def differences(estimate: Track, reference: Track) -> Differences:
    p = interpolate(estimate, reference.t_s)
    d = p - reference.p_inN_m
    ok = np.all(np.isfinite(d), axis=1)
    return Differences(reference.t_s[ok], np.hypot(d[ok, 0], d[ok, 1]), -d[ok, 2])


def stats(values: np.ndarray) -> dict[str, float | int | None]:
    """``{n, median, p95, max}`` of the absolute values."""
    a = np.abs(np.asarray(values, float))
    if a.size == 0:
        return {"n": 0, "median": None, "p95": None, "max": None}
    return {"n": int(a.size), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


def agreement(diff: Differences, window: tuple[float, float]) -> dict[str, Any]:
    sel = (diff.t_s >= window[0]) & (diff.t_s <= window[1])
    return {"horizontal_m": stats(diff.horizontal_m[sel]), "vertical_m": stats(diff.vertical_m[sel])}


def first_saturation_s(records: Sequence[Any]) -> float | None:
    """Time of the first IMU sample at the full scale (2000 deg/s, 16 g), s, or None."""
    from datasets.logs.mavlink_log import ACCEL_FULL_SCALE_MPS2, GYRO_FULL_SCALE_RADPS
    from datasets.records import ImuSample

    for r in records:
        if isinstance(r, ImuSample) and (
                np.max(np.abs(r.omega_BinB_radps)) >= GYRO_FULL_SCALE_RADPS
                or np.max(np.abs(r.f_BinB_mps2)) >= ACCEL_FULL_SCALE_MPS2):
            return r.t_ns / 1e9
    return None


def imu_rate_hz(records: Sequence[Any]) -> float:
    from datasets.records import ImuSample

    t = [r.t_ns for r in records if isinstance(r, ImuSample)]
    if len(t) < 2 or t[-1] <= t[0]:
        return 0.0
    return (len(t) - 1) / ((max(t) - min(t)) / 1e9)


# --------------------------------------------------------------------------------------------
# sensors: innovations, test ratios, rejections
# --------------------------------------------------------------------------------------------
def aid_series(outputs: Sequence[Any]) -> dict[str, dict[str, np.ndarray]]:
    """Per sensor: capture time (s), test ratio, fused flag, innovation norm (last status of
    each measurement)."""
    from fusion.outputs import AidStatus

    last: dict[tuple, Any] = {}
    for o in outputs:
        if isinstance(o, AidStatus) and o.sensor not in ("imu", "other", "camera_exposure"):
            last[(o.sensor, o.t_ns, o.arrival_t_ns)] = o
    out: dict[str, dict[str, list]] = {}
    for s in last.values():
        d = out.setdefault(s.sensor, {"t_s": [], "ratio": [], "fused": [], "innovation": [],
                                      "reason": []})
        d["t_s"].append(s.t_ns / 1e9)
        d["ratio"].append(s.test_ratio)
        d["fused"].append(s.fused)
        inn = np.asarray(s.innovation, float)
        d["innovation"].append(float(np.linalg.norm(inn)) if inn.size else math.nan)
        d["reason"].append(s.reason)
    res = {}
    for sensor, d in sorted(out.items()):
        order = np.argsort(d["t_s"], kind="stable")
        res[sensor] = {k: np.asarray(v)[order] for k, v in d.items()}
    return res


# --------------------------------------------------------------------------------------------
# the runs
# --------------------------------------------------------------------------------------------
@dataclass
class Analysis:
    """Everything the report shows (``summary`` is also written as JSON)."""

    summary: dict[str, Any]
    tracks: dict[str, Track] = field(default_factory=dict)
    diffs: dict[str, Differences] = field(default_factory=dict)
    aids: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    integrity: list[Any] = field(default_factory=list)
    integrity_events: list[Any] = field(default_factory=list)
    fault_diff: Differences | None = None
    overlays: list[dict[str, Any]] = field(default_factory=list)


def _load_faults(name_or_path: str):
    """Faults of a fault scenario (a built-in name of ``faults/builtin/scenario/`` or a TOML
    file): its ``[[fault]]`` tables; the rest (approach, filter settings) is for simulations."""
    from datasets.errors import ConfigError
    from faults.scenario import faults_from_tables, resolve

    source, table, _ = resolve("scenario", name_or_path)
    if "fault" not in table:
        raise ConfigError(source, "fault", "no [[fault]] tables")
    return faults_from_tables(source, table["fault"])


def run(args: argparse.Namespace) -> int:
    from datasets.errors import ConfigError, RunwaynavError
    from datasets.logs.mavlink_log import MIN_IMU_RATE_HZ
    from datasets.records import ImuSample
    from fusion.options import FusionOptions, load_fusion_options
    from fusion.outputs import FilterEvent, jsonable
    from runwaynav import report
    from runwaynav.commands import replay
    from runwaynav.rig import rig_for_log
    from runwaynav import video_analysis

    video_analysis.check_video_arguments(args)
    out_dir = Path(args.out)
    options = load_fusion_options(args.config) if args.config else FusionOptions()
    faults = _load_faults(args.faults) if args.faults else []
    c0 = time.process_time()
    log = replay.load_log(args.log, args.gnss_latency_ms)
    read_cpu_s = time.process_time() - c0
    for w in log.warnings:
        print(f"runwaynav: warning: {w}", file=sys.stderr)
    records, metadata = log.records, log.metadata
    if not records:
        raise RunwaynavError(f"{args.log}: the log holds no records")
    options, notes = replay.options_for_log(options, metadata, profile=not args.config)
    warnings = list(log.warnings)
    try:
        rig = rig_for_log(metadata, records, runway=args.runway,
                          cameras=video_analysis.camera_for_video(args, metadata))
    except ConfigError as exc:
        if args.runway is not None or args.video is not None:
            raise
        # nothing anchors a local frame (no runway, no 3-D fix): report the streams only
        warnings.append(f"{exc.reason}: no positions to analyse")
        return _streams_only(args, log, warnings, notes, out_dir)
    frame = rig.runway.frame
    video = None
    if args.video is not None:
        video = video_analysis.run_video(args, records, rig, warnings)
        if video.camera_name not in rig.cameras:  # the filter needs the video's camera model
            rig = type(rig)(rig.runway, {**rig.cameras, video.camera_name: video.camera}, rig.note,
                            rig.site)
        records = video_analysis.merge(records, video, notes)

    rate = imu_rate_hz(records)
    can_propagate = rate >= MIN_IMU_RATE_HZ
    if not can_propagate:
        what = "no IMU samples" if not any(isinstance(r, ImuSample) for r in records) else (
            f"the IMU at {rate:.1f} Hz is too slow to propagate (needs >= {MIN_IMU_RATE_HZ:.0f} Hz)")
        warnings.append(f"{what}: no filter run; the report compares the GNSS fixes with the "
                        "autopilot's estimate instead")

    faulted = records
    fault_summary: dict[str, Any] | None = None
    if faults:
        from faults.context import context_for_log
        from faults.models import apply_faults

        qnh = float(metadata.get("baro_qnh_reference_hpa", "1013.25"))
        ctx = context_for_log(records, frame, qnh_hpa=qnh)
        ctx = type(ctx)(frame=ctx.frame, t0_ns=ctx.t0_ns, distance_of=ctx.distance_of,
                        qnh_hpa=qnh, elevation_amsl_m=float(rig.runway.elevation_m))
        faulted = apply_faults(records, faults, ctx)
        fault_summary = {"file": str(args.faults), "faults": [type(f).__name__ for f in faults],
                         "t0_s": ctx.t0_ns / 1e9}

    ap_tracks = autopilot_tracks(records, frame, metadata)
    ref = reference_track(ap_tracks)
    truth = truth_track(records)
    if ref is None and len(truth) > 1:  # a simulated log: the truth is the reference
        ref = truth
    gnss = gnss_track(faulted, frame)
    t_sat = first_saturation_s(records)
    t_end = max(r.t_ns for r in records) / 1e9

    summary = _base_summary(args, log, warnings, notes)
    summary.update({"rig": rig.note, "propagation": can_propagate,
                    "reference": ref.name if ref is not None else None,
                    "first_imu_saturation_s": t_sat, "read_cpu_s": read_cpu_s})
    analysis = Analysis(summary, tracks=dict(ap_tracks))
    if video is not None:
        summary["video"] = video.summary
        analysis.overlays = video.overlays
    if len(gnss):
        analysis.tracks["GNSS"] = gnss

    mcap_outputs: list[Any] = []
    if can_propagate:
        inputs = replay.filter_inputs(faulted)
        duration = replay.imu_duration_s(inputs)
        runs: dict[str, Any] = {}
        estimators = [("graph", "ours (graph)")] + ([] if args.no_ekf else [("ekf", "EKF baseline")])
        for est, label in estimators:
            if est == "graph" and (args.integrity or args.integrity_config):
                filt, note = replay.make_integrity_monitor(
                    options, args.integrity_config, rig.runway, metadata, rig.cameras, faulted)
                notes.append(note)
            else:
                filt = replay.make_filter(est, options, rig.runway, metadata, rig.cameras)
            runs[label] = replay.run_filter(filt, inputs, f"filter: {est}")
            summary["realtime_factor"][est] = duration / runs[label].cpu_s if runs[label].cpu_s > 0 else None
        ours = runs["ours (graph)"]
        mcap_outputs = [FilterEvent(0, "metadata", n) for n in notes] + ours.outputs
        summary["events"] = [{"t_s": o.t_ns / 1e9, "kind": o.kind, "message": o.message}
                             for o in mcap_outputs if isinstance(o, FilterEvent)]
        for label, r in runs.items():
            tr = state_track(r.outputs, label)
            analysis.tracks[label] = tr
            summary["measurements"][label] = replay.measurement_counts(r.outputs)
        analysis.aids = aid_series(ours.outputs)
        if video is not None:
            summary["video"]["vision_errors"] = video_analysis.vision_table(
                ours.outputs, video, rig.runway)
            summary["video"]["fused"] = summary["measurements"]["ours (graph)"].get(
                "vision", {"fused": 0})["fused"]
        _integrity_parts(analysis, ours.outputs)
        t_init = analysis.tracks["ours (graph)"].t_s[0] if len(analysis.tracks["ours (graph)"]) else t_end
        window = (float(t_init), float(min(t_end, t_sat) if t_sat is not None else t_end))
        summary["window_s"] = list(window)
        for label in runs:
            est_track = analysis.tracks[label]
            if ref is not None and len(est_track):
                d = differences(est_track, ref)
                analysis.diffs[f"{label} - {ref.name}"] = d
                summary["agreement"][f"{label} - {ref.name}"] = {
                    "window": agreement(d, window), "whole_log": agreement(d, (-math.inf, math.inf))}
            if len(gnss) and len(est_track):
                d = differences(est_track, gnss)
                analysis.diffs[f"{label} - GNSS"] = d
                summary["agreement"][f"{label} - GNSS"] = {
                    "window": agreement(d, window), "whole_log": agreement(d, (-math.inf, math.inf))}
        if ref is not None and len(gnss):  # the autopilot against its own GNSS, for scale
            d = differences(ref, gnss)
            summary["agreement"][f"{ref.name} - GNSS"] = {
                "window": agreement(d, window), "whole_log": agreement(d, (-math.inf, math.inf))}
        if faults:
            clean = replay.run_filter(
                replay.make_filter("graph", options, rig.runway, metadata, rig.cameras),
                replay.filter_inputs(records), "filter: unfaulted")
            clean_track = state_track(clean.outputs, "unfaulted")
            analysis.tracks["ours, unfaulted"] = clean_track
            fd = differences(analysis.tracks["ours (graph)"], clean_track)
            analysis.fault_diff = fd
            fault_summary.update({
                "faulted_minus_unfaulted": agreement(fd, window),
                "measurements_unfaulted": replay.measurement_counts(clean.outputs),
                "measurements_faulted": summary["measurements"]["ours (graph)"],
            })
            if ref is not None and len(clean_track):
                summary["agreement"][f"ours, unfaulted - {ref.name}"] = {
                    "window": agreement(differences(clean_track, ref), window)}
    else:
        window = (gnss.t_s[0] if len(gnss) else 0.0, t_end)
        summary["window_s"] = list(window)
        if ref is not None and len(gnss):
            d = differences(gnss, ref)
            analysis.diffs[f"GNSS - {ref.name}"] = d
            summary["agreement"][f"GNSS - {ref.name}"] = {
                "window": agreement(d, window), "whole_log": agreement(d, (-math.inf, math.inf))}
    if fault_summary is not None:
        if "integrity" in summary:  # what the monitor made of the faults
            fault_summary["excluded"] = summary["integrity"]["excluded"]
            fault_summary["integrity_alerts"] = summary["integrity"]["alerts"]
        summary["faults"] = fault_summary

    out_dir.mkdir(parents=True, exist_ok=True)
    if mcap_outputs:
        shown = {f"/reference/{name.lower()}/pose": (tr.t_s, tr.p_inN_m)
                 for name, tr in analysis.tracks.items()
                 if name in ap_tracks or name == "GNSS"}
        replay.write_result_mcap(out_dir / "result.mcap", mcap_outputs, {
            **metadata, "generator": "runwaynav analyze", "source_log": str(args.log),
            **({"faults": str(args.faults)} if args.faults else {})}, shown)
        summary["result_mcap"] = str(out_dir / "result.mcap")
    (out_dir / "summary.json").write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    report.write_report(out_dir / "report.html", analysis)
    _print(summary, out_dir)
    return 0


def _base_summary(args, log, warnings: list[str], notes: list[str]) -> dict[str, Any]:
    from runwaynav.commands import replay

    metadata = log.metadata
    return {
        "log": str(args.log), "format": metadata.get("log_format", Path(args.log).suffix[1:]),
        "partial": log.partial, "duration_s": replay.imu_duration_s(log.records) or None,
        "rig": "", "warnings": warnings, "notes": notes,
        "metadata": {k: v for k, v in metadata.items() if k.startswith(
            ("imu_", "gnss_", "baro_", "autopilot_", "log_"))},
        "streams": _streams(log.report), "imu_rate_hz": imu_rate_hz(log.records),
        "propagation": False, "reference": None, "first_imu_saturation_s": None,
        "realtime_factor": {}, "measurements": {}, "agreement": {}, "events": [],
    }


def _streams_only(args, log, warnings: list[str], notes: list[str], out_dir: Path) -> int:
    """The report of a log that gives no position: its streams and warnings."""
    from fusion.outputs import jsonable
    from runwaynav import report

    summary = _base_summary(args, log, warnings, notes)
    summary["rig"] = "none: nothing anchors a local frame"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "summary.json").write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    report.write_report(out_dir / "report.html", Analysis(summary))
    _print(summary, out_dir)
    return 0


def _integrity_parts(analysis: Analysis, outputs: Sequence[Any]) -> None:
    from fusion import outputs as fo
    from runwaynav.commands.replay import integrity_summary

    summary = integrity_summary(outputs)
    if summary is None:
        return
    analysis.integrity = [o for o in outputs if isinstance(o, fo.IntegrityStatus)]
    analysis.integrity_events = [o for o in outputs if isinstance(o, fo.IntegrityEvent)]
    analysis.summary["integrity"] = summary


def _streams(report: Any) -> dict[str, Any]:
    if report is None:
        return {}
    return {name: {"count": s.count, "rate_hz": round(s.rate_hz, 2),
                   "used": name in report.used.values()}
            for name, s in sorted(report.streams.items())}


def _print(summary: Mapping[str, Any], out_dir: Path) -> None:
    print(f"analyze {summary['log']}: {summary['rig']}")
    for name, a in summary["agreement"].items():
        w = a["window"]
        h, v = w["horizontal_m"], w["vertical_m"]
        if h["n"]:
            print(f"  {name:<34} horizontal median {h['median']:.2f} p95 {h['p95']:.2f} max "
                  f"{h['max']:.2f} m; vertical median {v['median']:.2f} p95 {v['p95']:.2f} max "
                  f"{v['max']:.2f} m ({h['n']} samples)")
    for est, f in summary["realtime_factor"].items():
        if f:
            print(f"  {est}: {f:.1f}x real time (process CPU)")
    v = summary.get("video")
    if v:
        c = v["clock"]
        p = c.get("pairing") or {}
        pairs = (f"{c['pairs_used']} trigger pairs used, {c['pairs_rejected']} rejected"
                 if c["mode"] == "camera_trigger" else
                 f"the triggers say {p['offset_ms']:.3f} ms ({p['pairs_used']} pairs)"
                 if p.get("offset_ms") is not None else "no trigger estimate")
        print(f"  video {v['source']}: {v['frames']} frames, {v['detected']} detected, "
              f"{v.get('fused', 0)} fused; clock ({c['mode']}) offset {c['offset_ms']:.3f} ms "
              f"+- {c['offset_sigma_ms']:.3f} ms; {pairs}")
    print(f"  -> {out_dir / 'report.html'}, {out_dir / 'summary.json'}"
          + (f", {summary['result_mcap']}" if "result_mcap" in summary else ""))
