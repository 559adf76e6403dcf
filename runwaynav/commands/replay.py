"""``runwaynav replay``: run the navigation filter over a log, write the result MCAP and a summary.

    runwaynav replay LOG --out result.mcap [--json summary.json] [--estimator graph|ekf]
                         [--vision-coupling pose|key-features] [--config fusion.toml]
                         [--runway NAME|FILE] [--gnss-latency-ms MS]
                         [--integrity] [--integrity-config integrity.toml]

The records are pushed in log (arrival) order, as a live system receives them. The result MCAP
(``docs/fusion.md``) holds, on JSON channels with self-describing schemas:

* ``/fusion/state``: :class:`fusion.outputs.StateEstimate` at IMU rate (current state and the
  marginal covariance of the node it comes from), view ``/fusion/state/pose``
  (``foxglove.PoseInFrame``, frame ``ned``);
* ``/fusion/smoothed``: :class:`fusion.outputs.SmoothedState` per node as it leaves the window,
  view ``/fusion/smoothed/pose``;
* ``/fusion/aid/<sensor>``: :class:`fusion.outputs.AidStatus` per fusion attempt;
* ``/fusion/events``: :class:`fusion.outputs.FilterEvent`;
* with ``--integrity`` (``fusion.integrity.IntegrityMonitor``: the published solution's outputs
  above, plus) ``/integrity/status`` (:class:`fusion.outputs.IntegrityStatus`: protection
  levels, alerts, exclusions per decision epoch) and ``/integrity/events``
  (:class:`fusion.outputs.IntegrityEvent`); the summary then has ``integrity``.

The JSON summary (``--json``): ``bins`` (per distance bin, errors of the current state against
the log's truth), ``nees`` (smoothed grid nodes), ``measurements`` (fused / rejected per reason,
per sensor), ``realtime_factor`` (log duration / filter wall time, writing excluded),
``update_ms`` and ``output_ms`` (median, p99), ``estimator``, ``vision_coupling``.

**Recorded flight logs** (DataFlash, tlog) carry defaults in their reader's metadata
(``datasets.logs.mavlink_log.MavlinkDecoder.metadata``, ``docs/analyze.md``); this command
applies the two that are not filter metadata:

* the logged IMU's noise densities (``imu_accel_noise_density``, ``imu_gyro_noise_density``)
  fill the IMU noise fields the options leave unset (``[imu]`` in ``--config`` wins);
* the GNSS latency (``gnss_latency_ms``, from the autopilot's own delay parameter, or
  ``--gnss-latency-ms``) moves the capture time of each fix that has none of its own
  (``t_ns == arrival_t_ns``) to ``arrival - latency``.

Autopilot estimates in the log are references (``runwaynav analyze`` compares against them),
never pushed to the filter.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any


def register(sub) -> None:
    r = sub.add_parser("replay", help="run the navigation filter over a log")
    r.add_argument("log", help="log file (MCAP from runwaynav simulate, DataFlash .bin, .tlog)")
    r.add_argument("--out", required=True, help="result .mcap path")
    r.add_argument("--json", default=None, help="write the summary JSON here")
    r.add_argument("--estimator", choices=("graph", "ekf"), default="graph")
    r.add_argument("--vision-coupling", choices=("pose", "key-features"), default=None,
                   help="override the options' vision coupling")
    r.add_argument("--config", default=None, help="fusion options TOML")
    add_log_arguments(r)
    add_integrity_arguments(r)
    r.set_defaults(func=run)


def add_integrity_arguments(parser) -> None:
    """``--integrity`` and ``--integrity-config`` (``replay`` and ``analyze``)."""
    parser.add_argument("--integrity", action="store_true",
                        help="run the integrity monitor (fusion.integrity): a bank of filters, "
                             "fault detection and exclusion, protection levels")
    parser.add_argument("--integrity-config", default=None,
                        help="integrity options TOML (its [integrity] table; implies --integrity)")


def add_log_arguments(parser) -> None:
    """The options ``replay`` and ``analyze`` share for choosing how a log is flown."""
    parser.add_argument("--runway", default=None,
                        help="runway name or TOML file (default: from the log, else a stand-in "
                             "site runway at the first 3-D GNSS fix)")
    parser.add_argument("--gnss-latency-ms", type=float, default=None,
                        help="GNSS receiver latency, ms (default: the log's metadata, "
                             "e.g. the autopilot's delay parameter; else 0)")


# --------------------------------------------------------------------------------------------
# reading a log
# --------------------------------------------------------------------------------------------
@dataclass
class LoadedLog:
    """A log read for a run: records (GNSS latency applied), metadata and what was noticed.

    Attributes:
        records: every record, in arrival order.
        metadata: the reader's metadata.
        warnings: plain-language findings (damage, sparse streams, latency ...), for the user.
        report: the MAVLink reader's report, or None for other formats.
        partial: the log could not be read to its end, or is damaged (what was read is used).
        gnss_latency_ms: latency applied to the GNSS capture times here (beyond the reader's).
    """

    records: list[Any]
    metadata: dict[str, str]
    warnings: list[str] = field(default_factory=list)
    report: Any = None
    partial: bool = False
    gnss_latency_ms: float = 0.0


def load_log(path: str | Path, gnss_latency_ms: float | None = None) -> LoadedLog:
    """Read ``path`` with :func:`datasets.logs.open_log`; a damaged log keeps what was read.

    Raises:
        DatasetError: unreadable, or damaged before any record.
        ConfigError: a negative or absurd ``gnss_latency_ms``.
    """
    from datasets.errors import ConfigError, DatasetError
    from datasets.logs import open_log

    if gnss_latency_ms is not None and not (math.isfinite(gnss_latency_ms)
                                            and 0.0 <= gnss_latency_ms <= 5000.0):
        raise ConfigError("command line", "--gnss-latency-ms",
                          f"must be within [0, 5000] ms, got {gnss_latency_ms}")
    warnings: list[str] = []
    partial = False
    with open_log(path) as reader:
        try:
            records = reader.read_all()
        except DatasetError as exc:  # a damaged log: keep what could be read, say so
            records = list(exc.partial or [])
            if not records:
                raise
            partial = True
            warnings.append(f"{exc}; using the {len(records)} records read before the damage")
        metadata = dict(getattr(reader, "metadata", {}) or {})
        report = reader.report() if hasattr(reader, "report") else None
    if report is not None:
        warnings.extend(report.warnings)
        # byte-level damage the MAVLink readers stepped over (truncated end, resynchronisations)
        partial = partial or any(k.startswith(_DAMAGE) for k in report.rejected)
    latency = _gnss_latency_ms(metadata, gnss_latency_ms)
    if latency > 0:
        records, moved = shift_gnss_capture(records, latency)
        if moved:
            source = ("--gnss-latency-ms" if gnss_latency_ms is not None
                      else metadata.get("gnss_latency_source", "the log's metadata"))
            warnings = [w for w in warnings if "latency unknown" not in w]
            warnings.append(f"GNSS capture time = log time - {latency:g} ms (from {source}) "
                            f"for {moved} fixes")
        else:
            latency = 0.0
    return LoadedLog(records, metadata, warnings, report, partial, latency)


#: rejection reasons of the MAVLink readers that mean the file is damaged
_DAMAGE = ("incomplete record", "damaged bytes", "unusable FMT", "malformed packet")


def _gnss_latency_ms(metadata: Mapping[str, str], given: float | None) -> float:
    """Latency still to apply: the given one, else the metadata's, minus what the reader did."""
    try:
        applied = float(metadata.get("gnss_latency_applied_ms", "0"))
        wanted = float(given if given is not None else metadata.get("gnss_latency_ms", "0"))
    except ValueError:
        return 0.0
    if not (math.isfinite(applied) and math.isfinite(wanted)):
        return 0.0
    return max(wanted - applied, 0.0)


def shift_gnss_capture(records: Sequence[Any], latency_ms: float) -> tuple[list[Any], int]:
    """GNSS fixes whose capture time is their arrival time (the reader knew no better) get
    ``arrival_t_ns - latency``; fixes with a capture time of their own (a simulated log) and
    other records are unchanged. Returns the records and how many fixes moved."""
    from datasets.records import GnssFix

    dt_ns = int(round(latency_ms * 1e6))
    out, moved = [], 0
    for r in records:
        if isinstance(r, GnssFix) and r.t_ns == r.arrival_t_ns:
            r = replace(r, t_ns=max(r.arrival_t_ns - dt_ns, 0))
            moved += 1
        out.append(r)
    return out, moved


#: fusion options for a recorded flight log when no ``--config`` is given: a log has no truth
#: (no NEES, so no smoothed covariances) and a post-flight run needs no 10 Hz smoother updates
#: (the current state is still published at IMU rate); ~2x faster on log171 (docs/analyze.md)
LOG_PROFILE = {"update_period_s": 0.5, "smoothed_covariance_period_s": 0.0}

#: an autopilot's (consumer-grade) MEMS barometer on a small UAV has an error the white baro
#: model lacks (propwash, ground effect at takeoff): the Gauss-Markov part of the baro
#: consistency test's null (``baro_correlated_sigma_m`` m, ``baro_correlation_time_s`` s),
#: calibrated on log171's baro innovations: the variance of their sums over 1-20 attempts in
#: its worst regime of normal operation (ground and takeoff, 45-97 s; docs/fusion.md
#: "Barometer consistency")
AUTOPILOT_BARO_ERROR = {"baro_correlated_sigma_m": 0.62, "baro_correlation_time_s": 0.57}


def options_for_log(options, metadata: Mapping[str, str], profile: bool = False):
    """``options`` with the IMU noise densities the log's metadata gives, where unset, and
    (``profile``, for a recorded MAVLink log run without ``--config``) :data:`LOG_PROFILE`.
    A consumer-grade (autopilot's) IMU also gets the IMU monitor's implausible-rate bound
    raised to the gyro's range, unless configured: a small UAV's rates are not an approach
    aircraft's; and the same autopilot's barometer the correlated error of
    :data:`AUTOPILOT_BARO_ERROR` in its consistency test, unless configured.

    Returns ``(options, notes)``; each note says what was taken from where.
    """
    notes = []
    if profile and metadata.get("log_format") in ("dataflash", "tlog"):
        options = replace(options, **LOG_PROFILE)
        notes.append("recorded-log profile: " + ", ".join(f"{k} = {v:g}" for k, v in LOG_PROFILE.items()))
    imu = options.imu
    changes = {}
    for key, attr, unit in (("imu_accel_noise_density", "accel_noise_density", "m/s^2/sqrt(Hz)"),
                            ("imu_gyro_noise_density", "gyro_noise_density", "rad/s/sqrt(Hz)")):
        if getattr(imu, attr) is not None or key not in metadata:
            continue
        try:
            value = float(metadata[key])
        except ValueError:
            continue
        if math.isfinite(value) and value > 0:
            changes[attr] = value
            notes.append(f"IMU {attr.replace('_', ' ')} {value:g} {unit} from the log's metadata")
    if changes:
        options = replace(options, imu=replace(imu, **changes))
    from fusion.options import ImuMonitorOptions

    mon = options.imu_monitor
    approach_class_rate = ImuMonitorOptions.max_rate_radps  # the default, unless configured
    if (metadata.get("imu_grade") == "consumer" and mon.enabled
            and mon.max_rate_radps == approach_class_rate and mon.gyro_range_radps > mon.max_rate_radps):
        # an autopilot's log is a small UAV's: a multirotor or an aerobatic model holds rates an
        # approach-class aircraft never does (log171's quad tumbled at 6.2 rad/s for 1 s and was
        # bridged on a zero rate); only the stuck and saturation checks judge its gyro
        options = replace(options, imu_monitor=replace(mon, max_rate_radps=mon.gyro_range_radps))
        notes.append(f"IMU monitor: rates up to the gyro range ({mon.gyro_range_radps:g} rad/s) are "
                     "plausible for an autopilot's (small UAV's) consumer-grade IMU")
    if (metadata.get("imu_grade") == "consumer" and options.baro_correlated_sigma_m == 0.0
            and options.baro_correlation_time_s == 0.0):  # the defaults: white, the simulator's
        # log171's takeoff (the baro 2.6 m low at spin-up, 2.9 m high at lift-off) failed the
        # white test, which then kept the baro out for 58 s (docs/fusion.md)
        options = replace(options, **AUTOPILOT_BARO_ERROR)
        notes.append("baro consistency test: an autopilot's barometer, correlated error "
                     + ", ".join(f"{k} = {v:g}" for k, v in AUTOPILOT_BARO_ERROR.items()))
    return options, notes


# --------------------------------------------------------------------------------------------
# running a filter
# --------------------------------------------------------------------------------------------
def make_filter(estimator: str, options, runway, metadata, cameras, *,
                latency_history: int | None = None):
    """A :class:`fusion.filter.NavigationFilter` (``graph``) or :class:`fusion.ekf.EkfFilter`.

    ``latency_history``: the graph filter's latency samples kept per list (None: its default,
    which a replay's summary reads; ``live`` keeps its own statistics and passes a small one)."""
    from datasets.errors import RunwaynavError

    if estimator == "graph":
        from fusion.filter import LATENCY_HISTORY, NavigationFilter
        return NavigationFilter(options, runway, metadata, cameras,
                                latency_history=(LATENCY_HISTORY if latency_history is None
                                                 else latency_history))
    try:
        from fusion.ekf import EkfFilter, EkfOptions
    except ImportError as exc:
        raise RunwaynavError(f"--estimator ekf: the EKF baseline is not available ({exc})") from None
    return EkfFilter(EkfOptions(fusion=options), runway, metadata, cameras)


def make_integrity_monitor(options, config_path: str | None, runway, metadata, cameras,
                           records: Sequence[Any]):
    """A :class:`fusion.integrity.IntegrityMonitor` over the graph filter.

    Without ``config_path`` the default options monitor only the sensors the log has records of
    (a sub-solution per absent sensor would only repeat the published one). Returns
    ``(monitor, note)``.

    Raises:
        RunwaynavError: the integrity monitor is not available.
        ConfigError: a bad integrity options file.
    """
    from datasets.errors import RunwaynavError

    try:
        from fusion.integrity import (SENSOR_RECORDS, IntegrityMonitor, IntegrityOptions,
                                      load_integrity_options)
    except ImportError as exc:
        raise RunwaynavError(f"--integrity: the integrity monitor is not available ({exc})") from None
    if config_path:
        iopt = load_integrity_options(config_path)
        note = f"integrity options from {config_path}"
    else:
        iopt = IntegrityOptions()
        present = tuple(s for s in iopt.monitored
                        if any(isinstance(r, SENSOR_RECORDS[s]) for r in records))
        iopt = replace(iopt, monitored=present)
        note = f"integrity: monitored sensors (those in the log) {', '.join(present) or 'none'}"
    return IntegrityMonitor(options, iopt, runway, metadata, cameras), note


def integrity_summary(outputs: Sequence[Any]) -> dict[str, Any] | None:
    """Protection levels, availability, alerts and exclusions of a monitored run (None when the
    outputs hold no integrity status)."""
    import numpy as np

    from fusion import outputs as fo

    status_cls = getattr(fo, "IntegrityStatus", None)
    event_cls = getattr(fo, "IntegrityEvent", None)
    if status_cls is None:
        return None
    st = [o for o in outputs if isinstance(o, status_cls)]
    ev = [o for o in outputs if event_cls is not None and isinstance(o, event_cls)]
    if not st and not ev:
        return None

    def pl(values: list[float]) -> dict[str, Any]:
        a = np.asarray(values, float)
        a = a[np.isfinite(a)]
        if not a.size:
            return {"n": 0, "median": None, "p95": None, "max": None}
        return {"n": int(a.size), "median": float(np.median(a)),
                "p95": float(np.percentile(a, 95)), "max": float(a.max())}

    excluded: list[str] = []
    for s in st:
        for x in s.excluded or ():
            if x not in excluded:
                excluded.append(str(x))
    return {
        "statuses": len(st),
        "available_fraction": float(np.mean([bool(s.available) for s in st])) if st else None,
        "alerts": int(sum(bool(s.alert) for s in st)),
        "hpl_m": pl([s.hpl_m for s in st]), "vpl_m": pl([s.vpl_m for s in st]),
        "hal_m": float(st[0].hal_m) if st else None, "val_m": float(st[0].val_m) if st else None,
        "excluded": excluded,
        "events": [{"t_s": e.t_ns / 1e9, "kind": e.kind, "sensor": e.sensor, "reason": e.reason}
                   for e in ev],
    }


@dataclass
class Run:
    """What one filter produced over a log."""

    outputs: list[Any]
    wall_s: float  # filter time (perf counter), writing excluded
    cpu_s: float  # process CPU time of the same
    push_ms: dict[str, list[float]]
    filt: Any


def filter_inputs(records: Sequence[Any]) -> list[Any]:
    """The records a filter is fed: not the truth, not the autopilot's estimates."""
    from datasets.records import AutopilotEstimate, Truth

    return [r for r in records if not isinstance(r, (Truth, AutopilotEstimate))]


def run_filter(filt, inputs: Sequence[Any], label: str = "replaying") -> Run:
    """Push ``inputs`` in order, then ``finish()``; times each push."""
    from datasets.records import ImuSample
    from runwaynav.commands import progress_bar

    outputs: list[Any] = []
    push_ms: dict[str, list[float]] = {"imu": [], "other": []}
    wall = 0.0
    c0 = time.process_time()
    with progress_bar() as bar:
        task = bar.add_task(label, total=len(inputs))
        for k, rec in enumerate(inputs):
            t0 = time.perf_counter()
            out = filt.push(rec)
            dt = time.perf_counter() - t0
            wall += dt
            push_ms["imu" if isinstance(rec, ImuSample) else "other"].append(dt * 1e3)
            outputs.extend(out)
            if k % 2000 == 0:
                bar.update(task, completed=k)
        t0 = time.perf_counter()
        if hasattr(filt, "finish"):
            outputs.extend(filt.finish())
        wall += time.perf_counter() - t0
    return Run(outputs, wall, time.process_time() - c0, push_ms, filt)


def write_result_mcap(path: str | Path, outputs: Sequence[Any], metadata: Mapping[str, str],
                      positions: Mapping[str, tuple[Any, Any]] | None = None) -> None:
    """The result MCAP: states, smoothed states, aid statuses, events (and, when the outputs
    hold them, ``/integrity/status`` and ``/integrity/events``), written by
    :func:`fusion.outputs.write_result_mcap` (the writer ``runwaynav live`` uses as well).

    ``positions``: extra tracks to show beside ours in Foxglove, topic -> ``(t_s (n,),
    p_inN_m (n, 3))``, written as ``foxglove.PoseInFrame`` (frame ``ned``, identity attitude).
    """
    from fusion.outputs import write_result_mcap as write

    write(path, outputs, metadata, positions)


def measurement_counts(outputs: Sequence[Any]) -> dict[str, dict[str, Any]]:
    """Fused / rejected-per-reason per sensor, one count per measurement (its last status)."""
    from fusion.outputs import AidStatus

    last: dict[tuple, AidStatus] = {}
    for o in outputs:
        if isinstance(o, AidStatus):
            last[(o.sensor, o.t_ns, o.arrival_t_ns, o.detail if o.sensor == "imu" else "")] = o
    measurements: dict[str, dict[str, Any]] = {}
    for s in last.values():
        m = measurements.setdefault(s.sensor, {"fused": 0, "rejected": Counter()})
        if s.fused:
            m["fused"] += 1
        else:
            m["rejected"][s.reason] += 1
    return {k: {"fused": v["fused"], "rejected": dict(v["rejected"])}
            for k, v in sorted(measurements.items())}


def imu_duration_s(inputs: Sequence[Any]) -> float:
    """Span of the IMU samples, s (the log's duration for the real-time factor)."""
    from datasets.records import ImuSample

    imu_t = [r.t_ns for r in inputs if isinstance(r, ImuSample)]
    return (max(imu_t) - min(imu_t)) / 1e9 if len(imu_t) > 1 else 0.0


# --------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    import numpy as np

    from datasets.errors import ConfigError, RunwaynavError
    from datasets.records import ImuSample, Truth
    from fusion import evaluation
    from fusion.options import FusionOptions, VisionCoupling, load_fusion_options
    from fusion.outputs import FilterEvent, SmoothedState, StateEstimate
    from runwaynav.rig import rig_for_log

    integrity = getattr(args, "integrity", False) or getattr(args, "integrity_config", None)
    if integrity and args.estimator != "graph":
        raise ConfigError("command line", "--integrity",
                          "the integrity monitor runs the graph filter: not with --estimator ekf")
    options = load_fusion_options(args.config) if args.config else FusionOptions()
    if args.vision_coupling:
        options = options.with_coupling(VisionCoupling(args.vision_coupling))
    log = load_log(args.log, getattr(args, "gnss_latency_ms", None))
    for w in log.warnings:
        print(f"runwaynav: warning: {w}", file=sys.stderr)
    records, metadata = log.records, log.metadata
    if not any(isinstance(r, ImuSample) for r in records):
        raise RunwaynavError(f"{args.log}: the log holds no IMU samples; nothing to replay")
    options, notes = options_for_log(options, metadata, profile=not args.config)
    rig = rig_for_log(metadata, records, runway=getattr(args, "runway", None))
    runway, cameras, rig_note = rig.runway, rig.cameras, rig.note
    if integrity:
        filt, note = make_integrity_monitor(options, args.integrity_config, runway, metadata,
                                            cameras, records)
        notes.append(note)
    else:
        filt = make_filter(args.estimator, options, runway, metadata, cameras)
    truth = {r.t_ns: r for r in records if isinstance(r, Truth)}
    inputs = filter_inputs(records)
    result = run_filter(filt, inputs)
    outputs = [FilterEvent(0, "metadata", n) for n in notes] + result.outputs
    wall = result.wall_s

    write_result_mcap(args.out, outputs, {**metadata, "generator": "runwaynav replay",
                                          "estimator": args.estimator,
                                          "vision_coupling": options.vision_coupling.value,
                                          "source_log": str(args.log)})

    # -- summary -------------------------------------------------------------------------
    measurements = measurement_counts(outputs)
    states = [o for o in outputs if isinstance(o, StateEstimate)]
    smoothed = [o for o in outputs if isinstance(o, SmoothedState)]
    R_NtoR = np.asarray(runway.frame.R_NtoR, float)
    dist, err = evaluation.errors(states, truth, R_NtoR)
    nees = evaluation.pose_nees(smoothed, truth)
    duration_s = imu_duration_s(inputs)
    update_ms = getattr(filt, "update_ms", None) or result.push_ms["other"]
    output_ms = getattr(filt, "output_ms", None) or result.push_ms["imu"]
    summary = {
        "bins": evaluation.distance_bins(dist, err) if truth else [],
        "nees": evaluation.nees_summary(nees),
        "measurements": measurements,
        "realtime_factor": duration_s / wall if wall > 0 else None,
        "update_ms": evaluation.latency_summary(update_ms),
        "output_ms": evaluation.latency_summary(output_ms),
        "estimator": args.estimator,
        "vision_coupling": options.vision_coupling.value,
    }
    integ = integrity_summary(outputs)
    if integ is not None:
        summary["integrity"] = integ
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    events = [o for o in outputs if isinstance(o, FilterEvent)]
    print(f"replay {args.log} with {args.estimator} ({options.vision_coupling.value}); rig from {rig_note}")
    print(f"  {len(inputs)} records, {duration_s:.1f} s in {wall:.2f} s "
          f"({summary['realtime_factor'] or 0:.1f}x real time), {len(states)} estimates, "
          f"{len(events)} events -> {args.out}")
    for name, m in measurements.items():
        rej = ", ".join(f"{r} {n}" for r, n in sorted(m["rejected"].items())) or "none rejected"
        print(f"  {name:<16} fused {m['fused']:>6}  {rej}")
    if integ is not None:
        print(f"  integrity: available {100 * (integ['available_fraction'] or 0):.0f} % of "
              f"{integ['statuses']} epochs, {integ['alerts']} in alert, excluded "
              f"{', '.join(integ['excluded']) or 'none'}")
    u = summary["update_ms"]
    if u["median"] is not None:
        print(f"  update ms median {u['median']:.2f} p99 {u['p99']:.2f}")
    if len(dist):
        e = np.abs(err)
        print(f"  error max |altitude| {e[:, 0].max():.3f} m, |lateral| {e[:, 1].max():.3f} m, "
              f"NEES mean {summary['nees']['mean'] if summary['nees']['mean'] is None else round(summary['nees']['mean'], 2)}")
    return 0
