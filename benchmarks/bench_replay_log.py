"""Replay of a real DataFlash log (``python -m benchmarks replay_log``): real-time factors.

The ArduCopter log ``dronekit_la_testdata_log171.bin`` (242.6 s of IMU at 49 Hz, GPS 4.9 Hz,
baro 9.8 Hz; ``/work/shared/data/flightlogs``, see its ``SOURCES.md``) is read and replayed
as ``runwaynav replay`` does (log defaults, GNSS latency, site runway), in this process:

* read, in the same process, the least CPU time of 3 runs each: the parse alone (our
  ``datasets.logs.dataflash`` scan + decode of the message types used, against pymavlink's
  ``DFReader_binary`` index pass and ``recv_msg`` loop), and the whole read (``open_log(...)
  .read_all()``, against :func:`dfreader_read`: the ``DFReader`` messages fed to the same
  decoder, the reader's path before ``datasets.logs.dataflash``), with their ratios;
* the factor-graph filter and the EKF baseline: log duration / process CPU time of the pushes
  (the real-time factor; CPU time because the machine is shared), and the fused counts;
* the full replay of each (the read plus the filter's pushes, least CPU time of 2 runs of the
  filter): its real-time factor, against the issue's 100x, and its ratio to the parse alone
  (the old numpy EKF is not kept in the tree, so no before-figure is measured here: see
  ``docs/fusion.md`` for it); the filters' first construction in the process (the EKF's:
  numba's import and its compiled kernels loaded from the cache, a compile when the cache is
  stale) is printed apart, and added in a last figure;
* a baseline in the same process: GTSAM preintegration of the same IMU samples alone, so the
  ratio filter / preintegration can be compared across machines.

The issue's target is a replay at >= 100x real time, the read included.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import gtsam
import numpy as np

LOG171 = Path(__file__).resolve().parents[2] / "shared" / "data" / "flightlogs" / \
    "dronekit_la_testdata_log171.bin"


def _log_path() -> Path:
    return Path(os.environ.get("RUNWAYNAV_LOG171", LOG171))


def dfreader_read(path: Path):
    """(records, report, metadata, bytes left unread) of ``path`` read by pymavlink's
    ``DFReader_binary`` into :class:`~datasets.logs.mavlink_log.DataflashDecoder`: the reference
    the DataFlash parser is compared with (speed here, values in ``tests/test_mavlink_logs.py``).
    For undamaged logs only (it has none of the reader's damage handling)."""
    from pymavlink import DFReader

    from datasets.logs.mavlink_log import DataflashDecoder

    dec = DataflashDecoder()
    reader = DFReader.DFReader_binary(str(path), zero_time_base=True)
    out = []
    try:
        while (msg := reader.recv_msg()) is not None:
            out.extend(dec.feed(msg))
        left = reader.data_len - reader.offset
    finally:
        reader.close()
    out.extend(dec.finish())
    meta = dec.metadata(out)
    out.sort(key=lambda r: (getattr(r, "arrival_t_ns", r.t_ns), r.t_ns))
    return out, dec.report, meta, left


def _cpu(fn, repeat: int = 3) -> float:
    """Least process CPU time of ``repeat`` calls of ``fn``, s."""
    best = float("inf")
    for _ in range(repeat):
        c0 = time.process_time()
        fn()
        best = min(best, time.process_time() - c0)
    return max(best, 1e-9)


def _parse_ours(path: Path) -> int:
    from datasets.logs import dataflash
    from datasets.logs.mavlink_log import DataflashDecoder

    raw = path.read_bytes()
    sc = dataflash.scan(raw)
    types = DataflashDecoder().message_types
    return sum(1 for _ in dataflash.messages(raw, sc, types, DataflashDecoder.batch_columns))


def _parse_dfreader(path: Path) -> int:
    from pymavlink import DFReader

    reader = DFReader.DFReader_binary(str(path), zero_time_base=True)
    n = 0
    while reader.recv_msg() is not None:
        n += 1
    reader.close()
    return n


def main() -> None:
    from datasets.records import ImuSample
    from fusion.options import FusionOptions
    from runwaynav.commands import replay
    from runwaynav.rig import rig_for_log

    path = _log_path()
    if not path.is_file():
        print(f"replay_log: {path} not found (set RUNWAYNAV_LOG171); skipped")
        return
    print(f"replay_log: load average {open('/proc/loadavg').read().split()[0]} "
          f"({os.cpu_count()} cores)")
    log = replay.load_log(path)
    read_cpu = _cpu(lambda: replay.load_log(path))
    ref_cpu = _cpu(lambda: dfreader_read(path))
    parse_cpu = _cpu(lambda: _parse_ours(path))
    ref_parse_cpu = _cpu(lambda: _parse_dfreader(path))
    options, _ = replay.options_for_log(FusionOptions(), log.metadata, profile=True)
    rig = rig_for_log(log.metadata, log.records)
    inputs = replay.filter_inputs(log.records)
    duration = replay.imu_duration_s(inputs)
    imu = [r for r in inputs if isinstance(r, ImuSample)]

    p = gtsam.PreintegrationParams.MakeSharedD(9.80)
    c0 = time.process_time()
    pim = gtsam.PreintegratedImuMeasurements(p, gtsam.imuBias.ConstantBias())
    for a, b in zip(imu, imu[1:]):
        pim.integrateMeasurement(a.f_BinB_mps2, a.omega_BinB_radps, (b.t_ns - a.t_ns) / 1e9)
    base_cpu = max(time.process_time() - c0, 1e-9)

    print(f"replay_log: {path.name}, {duration:.1f} s of IMU ({len(imu)} samples), "
          f"{len(inputs)} records")
    for what, ours, theirs in (("parse only", parse_cpu, ref_parse_cpu),
                               ("read (open_log + decode)", read_cpu, ref_cpu)):
        print(f"  {what:<25} datasets.logs.dataflash {ours:6.3f} s CPU ({duration / ours:7.1f}x "
              f"real time); pymavlink DFReader {theirs:6.3f} s ({duration / theirs:6.1f}x): "
              f"{theirs / ours:5.1f}x faster")
    print(f"  preintegration baseline    {base_cpu:6.3f} s CPU")
    full = {}
    for est in ("graph", "ekf"):
        c0 = time.process_time()
        filt = replay.make_filter(est, options, rig.runway, log.metadata, rig.cameras)
        build_cpu = time.process_time() - c0
        run = replay.run_filter(filt, inputs, f"bench {est}")
        again = replay.run_filter(
            replay.make_filter(est, options, rig.runway, log.metadata, rig.cameras), inputs,
            f"bench {est}")
        cpu = min(run.cpu_s, again.cpu_s)
        counts = replay.measurement_counts(run.outputs)
        fused = ", ".join(f"{k} {v['fused']}" for k, v in counts.items() if v["fused"])
        print(f"  {est:<6} filter CPU {cpu:6.2f} s: {duration / cpu:6.1f}x real time "
              f"(with the read {duration / (cpu + read_cpu):6.1f}x), "
              f"{cpu / base_cpu:7.0f}x the preintegration; update ms median "
              f"{np.median(getattr(filt, 'update_ms', None) or run.push_ms['other']):.2f}; "
              f"fused {fused}; first construction {build_cpu:.2f} s CPU")
        full[est] = (cpu + read_cpu, build_cpu)
    for est, (cpu, build_cpu) in full.items():
        print(f"  full replay, {est:<5} read + filter {cpu:6.2f} s CPU: {duration / cpu:6.1f}x real "
              f"time ({'meets' if duration / cpu >= 100 else 'misses'} the 100x target), "
              f"{cpu / parse_cpu:5.1f}x the parse alone; with DFReader's read "
              f"{duration / (cpu - read_cpu + ref_cpu):6.1f}x, with the first construction "
              f"{duration / (cpu + build_cpu):6.1f}x")


if __name__ == "__main__":
    main()
