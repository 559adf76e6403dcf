"""``runwaynav replay``: run the navigation filter over a log, write the result MCAP and a summary.

    runwaynav replay LOG --out result.mcap [--json summary.json] [--estimator graph|ekf]
                         [--vision-coupling pose|key-features] [--config fusion.toml]

The records are pushed in log (arrival) order, as a live system receives them. The result MCAP
(``docs/fusion.md``) holds, on JSON channels with self-describing schemas:

* ``/fusion/state``: :class:`fusion.outputs.StateEstimate` at IMU rate (current state and the
  marginal covariance of the node it comes from), view ``/fusion/state/pose``
  (``foxglove.PoseInFrame``, frame ``ned``);
* ``/fusion/smoothed``: :class:`fusion.outputs.SmoothedState` per node as it leaves the window,
  view ``/fusion/smoothed/pose``;
* ``/fusion/aid/<sensor>``: :class:`fusion.outputs.AidStatus` per fusion attempt;
* ``/fusion/events``: :class:`fusion.outputs.FilterEvent`.

The JSON summary (``--json``): ``bins`` (per distance bin, errors of the current state against
the log's truth), ``nees`` (smoothed grid nodes), ``measurements`` (fused / rejected per reason,
per sensor), ``realtime_factor`` (log duration / filter wall time, writing excluded),
``update_ms`` and ``output_ms`` (median, p99), ``estimator``, ``vision_coupling``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any


def register(sub) -> None:
    r = sub.add_parser("replay", help="run the navigation filter over a log")
    r.add_argument("log", help="log file (MCAP from runwaynav simulate)")
    r.add_argument("--out", required=True, help="result .mcap path")
    r.add_argument("--json", default=None, help="write the summary JSON here")
    r.add_argument("--estimator", choices=("graph", "ekf"), default="graph")
    r.add_argument("--vision-coupling", choices=("pose", "key-features"), default=None,
                   help="override the options' vision coupling")
    r.add_argument("--config", default=None, help="fusion options TOML")
    r.set_defaults(func=run)


def _make_filter(args, options, runway, metadata, cameras):
    from datasets.errors import RunwaynavError

    if args.estimator == "graph":
        from fusion.filter import NavigationFilter
        return NavigationFilter(options, runway, metadata, cameras)
    try:
        from fusion.ekf import EkfFilter, EkfOptions
    except ImportError as exc:
        raise RunwaynavError(f"--estimator ekf: the EKF baseline is not available ({exc})") from None
    return EkfFilter(EkfOptions(fusion=options), runway, metadata, cameras)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    from datasets.errors import RunwaynavError
    from datasets.errors import DatasetError
    from datasets.logs import McapLogWriter, open_log
    from datasets.records import ImuSample, Truth
    from fusion import evaluation
    from fusion.options import FusionOptions, VisionCoupling, load_fusion_options
    from fusion.outputs import AidStatus, FilterEvent, SmoothedState, StateEstimate, json_schema
    from runwaynav.commands import progress_bar
    from runwaynav.rig import rig_for_log

    options = load_fusion_options(args.config) if args.config else FusionOptions()
    if args.vision_coupling:
        options = options.with_coupling(VisionCoupling(args.vision_coupling))
    with open_log(args.log) as reader:
        try:
            records = reader.read_all()
        except DatasetError as exc:  # a damaged log: keep what could be read, say so
            records = list(exc.partial or [])
            if not records:
                raise
            print(f"runwaynav: warning: {exc}; replaying the {len(records)} records read "
                  "before the damage", file=sys.stderr)
        metadata = dict(getattr(reader, "metadata", {}) or {})
    if not any(isinstance(r, ImuSample) for r in records):
        raise RunwaynavError(f"{args.log}: the log holds no IMU samples; nothing to replay")
    rig = rig_for_log(metadata, records)
    runway, cameras, rig_note = rig.runway, rig.cameras, rig.note
    filt = _make_filter(args, options, runway, metadata, cameras)
    truth = {r.t_ns: r for r in records if isinstance(r, Truth)}
    inputs = [r for r in records if not isinstance(r, Truth)]

    outputs: list[Any] = []
    push_ms: dict[str, list[float]] = {"imu": [], "other": []}
    wall = 0.0
    with progress_bar() as bar:
        task = bar.add_task("replaying", total=len(inputs))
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

    schemas = {cls: json_schema(cls) for cls in (StateEstimate, SmoothedState, AidStatus, FilterEvent)}
    with McapLogWriter(args.out, metadata={**metadata, "generator": "runwaynav replay",
                                           "estimator": args.estimator,
                                           "vision_coupling": options.vision_coupling.value,
                                           "source_log": str(args.log)}) as w:
        for o in outputs:
            t = int(max(o.t_ns, 0))
            if isinstance(o, (StateEstimate, SmoothedState)):
                topic = "/fusion/state" if isinstance(o, StateEstimate) else "/fusion/smoothed"
                w.write_json(topic, f"runwaynav.{type(o).__name__}", schemas[type(o)], o.payload(), t)
                msg = PoseInFrame(frame_id="ned")
                msg.timestamp.seconds, msg.timestamp.nanos = t // 1_000_000_000, t % 1_000_000_000
                msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in o.p_BinN_m)
                qw, qx, qy, qz = (float(v) for v in o.q_BtoN_wxyz)
                msg.pose.orientation.w, msg.pose.orientation.x = qw, qx
                msg.pose.orientation.y, msg.pose.orientation.z = qy, qz
                w.write_foxglove(topic + "/pose", msg, t)
            elif isinstance(o, AidStatus):
                w.write_json(f"/fusion/aid/{o.sensor}", "runwaynav.AidStatus", schemas[AidStatus],
                             o.payload(), int(max(o.arrival_t_ns, 0)), t)
            elif isinstance(o, FilterEvent):
                w.write_json("/fusion/events", "runwaynav.FilterEvent", schemas[FilterEvent], o.payload(), t)

    # -- summary -------------------------------------------------------------------------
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
    measurements = {k: {"fused": v["fused"], "rejected": dict(v["rejected"])}
                    for k, v in sorted(measurements.items())}
    states = [o for o in outputs if isinstance(o, StateEstimate)]
    smoothed = [o for o in outputs if isinstance(o, SmoothedState)]
    R_NtoR = np.asarray(runway.frame.R_NtoR, float)
    dist, err = evaluation.errors(states, truth, R_NtoR)
    nees = evaluation.pose_nees(smoothed, truth)
    imu_t = [r.t_ns for r in inputs if isinstance(r, ImuSample)]
    duration_s = (max(imu_t) - min(imu_t)) / 1e9 if len(imu_t) > 1 else 0.0
    update_ms = getattr(filt, "update_ms", None) or push_ms["other"]
    output_ms = getattr(filt, "output_ms", None) or push_ms["imu"]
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
    u = summary["update_ms"]
    if u["median"] is not None:
        print(f"  update ms median {u['median']:.2f} p99 {u['p99']:.2f}")
    if len(dist):
        e = np.abs(err)
        print(f"  error max |altitude| {e[:, 0].max():.3f} m, |lateral| {e[:, 1].max():.3f} m, "
              f"NEES mean {summary['nees']['mean'] if summary['nees']['mean'] is None else round(summary['nees']['mean'], 2)}")
    return 0
