"""Speed and accuracy of the factor-graph filter (``python -m benchmarks fusion``).

**Speed.** A 60 s approach of the built-in ``septfonds-wide`` scenario (IMU 200 Hz, GNSS 5 Hz,
baro 25 Hz, ILS 10 Hz, one camera at 10 Hz) is simulated once and replayed through
:class:`fusion.filter.NavigationFilter` in this process (one core): the real-time factor
(flight time / filter wall time, and per CPU second of the process, which the other jobs on a
shared machine disturb less), the smoother update latency (median, p99: one update per
``update_period_s``), the current-state output time per IMU sample, and the window size and the
process's resident memory at one third and at the end of the run (flat when the lag is fixed).
Baselines in the same run: GTSAM preintegration of the same IMU samples alone, and the EKF
(``fusion.ekf``) on the same records (CPU ratio graph / EKF). The update time is the thread CPU
time from the batch to the new estimate in the output predictor; the marginalisation of the
nodes leaving the window (with the covariances they publish, and the newest node's marginal for
the gates) follows it and is timed on its own. A/B in the same process (``AB_CASES``), each
default against the path it replaced, interleaved: ``linearize_from_gate`` off (GTSAM
linearises the predicted measurements' Python factors, before 2026-12-15) and on, and
``vision_bias`` off (fixes fused as white noise, before 2026-12-15) and on (the vision-error
state, 6 more values per node), and ``vision_bias_from_first_fix`` off (``W`` on every node
from the start) and on (``W`` from a camera's first fix, the same estimate), and
``relinearize_at_start`` off and on (the first 10 updates relinearise every variable); per variant the
replay's process CPU time (best of ``AB_PAIRS``) and the updates' thread CPU (total, median,
p99; medians over the pairs). The slowest 1 % of the default replay's updates are listed with
what they contained (``SmootherGraph.update_log``), and the update CPU per kind of update.

**Accuracy.** The built-in ``septfonds-gnss-loss`` (2 km to 50 m, GNSS lost 600 m before the
threshold): per distance bin the 95th percentile of the altitude and lateral errors of the raw vision
fixes (the body position they imply through the camera mount), of the EKF baseline
(``fusion.ekf``, when present) and of the factor graph (current state at IMU rate), and the
graph's NEES (smoothed grid nodes, ``fusion.evaluation``).

**Consistency.** A Monte Carlo set (``MC_SEEDS`` seeds of ``septfonds-wide`` from 400 m): the
average smoothed-pose NEES over all nodes against the two-sided 95 % bounds of the mean of that
many chi-square(6) samples, ``chi2.ppf([0.025, 0.975], 6 n) / n``, and per seed.
"""
from __future__ import annotations

import os
import time
from dataclasses import replace

import gtsam
import numpy as np

from datasets.records import ImuSample, VisionFix
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from fusion import evaluation
from fusion.factors.vision import mount_pose
from fusion.filter import NavigationFilter
from fusion.options import FusionOptions
from fusion.outputs import SmoothedState, StateEstimate

FLIGHT_S = 60.0
MC_SEEDS = 8
AB_PAIRS = 3


def _cameras(sc):
    return {c.camera.name: c.camera for c in sc.cameras}


def _rss_mb() -> float:
    """Resident set size of this process, MB (Linux ``/proc``; NaN elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return float("nan")


def _replay(options: FusionOptions, sc, res) -> tuple[float, NavigationFilter]:
    """Process CPU time of one replay of ``res.records`` through a new filter, and the filter."""
    f = NavigationFilter(options, sc.runway, res.metadata, _cameras(sc))
    c0 = time.process_time()
    for r in res.records:
        f.push(r)
    return time.process_time() - c0, f


def _speed() -> None:
    sc = load_scenario("septfonds-wide")
    probe = simulate(replace(sc, start_distance_m=600.0, cameras=()))
    ground_speed = (600.0 - sc.end_distance_m) / probe.trajectory.duration_s
    sc = replace(sc, start_distance_m=sc.end_distance_m + FLIGHT_S * ground_speed)
    res = simulate(sc)
    flown = res.trajectory.duration_s
    imu = [r for r in res.records if isinstance(r, ImuSample)]

    f = NavigationFilter(FusionOptions(), sc.runway, res.metadata, _cameras(sc))
    marks = {}
    n = len(res.records)
    wall = 0.0
    cpu0 = time.process_time()
    for k, r in enumerate(res.records):
        t0 = time.perf_counter()
        f.push(r)
        wall += time.perf_counter() - t0
        if k in (n // 3, n - 1):
            marks[k] = (_rss_mb(), len(f.timeline.nodes), len(f.timeline.imu))
    cpu = time.process_time() - cpu0  # less sensitive than wall time to the other jobs
    # baselines in the same process: the EKF (fusion.ekf) on the same records, and GTSAM
    # preintegration of the same samples, nothing else
    ekf_cpu = None
    try:
        from fusion.ekf import EkfFilter, EkfOptions
        ekf = EkfFilter(EkfOptions(), sc.runway, res.metadata, _cameras(sc))
        c0 = time.process_time()
        for r in res.records:
            ekf.push(r)
        ekf_cpu = time.process_time() - c0
    except ImportError:
        pass
    p = gtsam.PreintegrationParams.MakeSharedD(9.81)
    pim = gtsam.PreintegratedImuMeasurements(p, gtsam.imuBias.ConstantBias())
    t0 = time.perf_counter()
    for s in imu:
        pim.integrateMeasurement(s.f_BinB_mps2, s.omega_BinB_radps, 0.005)
    base = time.perf_counter() - t0

    u = evaluation.latency_summary(f.update_ms)
    o = evaluation.latency_summary(f.output_ms)
    print(f"benchmark fusion: scenario {sc.name}, {flown:.1f} s flown, {n} records "
          f"({len(imu)} IMU), factor graph, lag {f.options.lag_s} s")
    print(f"  replay            {wall:7.2f} s   ({flown / wall:.1f}x real time; target >= 200x)")
    print(f"  replay CPU time   {cpu:7.2f} s   ({flown / cpu:.1f}x real time per CPU second)")
    print(f"  smoother update   median {u['median']:.2f} ms, p99 {u['p99']:.2f} ms "
          f"({len(f.update_ms)} updates; target p99 <= 2 ms)")
    print(f"  output per IMU    median {o['median'] * 1e3:.1f} us, p99 {o['p99'] * 1e3:.1f} us "
          f"(target <= 200 us)")
    uc = evaluation.latency_summary(getattr(f, "update_cpu_ms", []))
    if uc["median"] is not None:  # thread CPU time: not inflated by preemption
        print(f"  update CPU time   median {uc['median']:.2f} ms, p99 {uc['p99']:.2f} ms "
              "(batch, ISAM2 update, new estimate in the output predictor)")
    mc = evaluation.latency_summary(getattr(f, "marginalise_cpu_ms", []))
    if mc["median"] is not None:  # after each update: nodes leaving the window
        print(f"  marginalisation   CPU median {mc['median']:.2f} ms, p99 {mc['p99']:.2f} ms, "
              f"total {sum(f.marginalise_cpu_ms) / 1e3:.2f} s (after each update: the nodes "
              "leaving the window, once a second with their published covariances; the gates' "
              "covariance of the newest node every covariance_period_s)")
    _slowest(f)
    for k, (mb, nodes, buf) in marks.items():
        print(f"  at record {k:>6}: resident {mb:6.1f} MB, {nodes} nodes, {buf} IMU samples buffered")
    print(f"  baseline: GTSAM preintegration of the {len(imu)} samples alone {base:.3f} s "
          f"(replay/baseline = {wall / base:.0f}x)")
    if ekf_cpu is not None:
        print(f"  baseline: EKF (fusion.ekf) on the same records {ekf_cpu:.2f} s CPU "
              f"({flown / ekf_cpu:.1f}x real time; graph/EKF CPU = {cpu / ekf_cpu:.2f})")
    # A/B in the same process, interleaved so that both variants see the same load: each
    # default against the path it replaced
    for name, before, label_b, label_a in AB_CASES:
        _ab(name, before, label_b, label_a, sc, res)


def _slowest(f: NavigationFilter) -> None:
    """The slowest 1 % of the updates (thread CPU) with what they contained
    (``SmootherGraph.update_log``), and the update CPU per kind of update."""
    log = [i for i in f.graph.update_log if not i.restart]
    cpu = list(f.update_cpu_ms)
    if not cpu or len(log) != len(cpu):  # a restart's update is not timed: the pairs are lost
        print(f"  slowest updates: not paired ({len(log)} logged, {len(cpu)} timed)")
        return
    t0 = log[0].t_ns
    order = sorted(range(len(cpu)), key=lambda k: -cpu[k])
    n = max(1, len(cpu) // 100)
    print(f"  slowest 1 % of the updates ({n} of {len(cpu)}; t since the first update, s; re-elim /"
          " relin: variables re-eliminated / relinearised; py: nonlinear Python factors):")
    for k in order[:n + 2]:
        i = log[k]
        print(f"    {cpu[k]:6.2f} ms  t {(i.t_ns - t0) / 1e9:5.1f}  nodes {i.nodes:2d} keys {i.keys:3d}  "
              f"re-elim {i.reeliminated:3d} relin {i.relinearized:3d}{' (check)' if i.relin_check else ''}"
              f"{' whole window' if i.whole_window else ''}  new nodes {i.new_nodes} removals {i.removals} "
              f"factors {i.factors} py {i.python}{'' if i.converged else ' (before linearize_once)'}"
              f"{f'  new W {i.new_w}' if i.new_w else ''}"
              f"{f'  after marginalising {i.marginalised}' if i.marginalised else ''}")
    after = [cpu[k] for k, i in enumerate(log) if i.marginalised]
    if after:
        print(f"    updates right after a marginalisation: {len(after)}, median {np.median(after):.2f} ms, "
              f"{int(np.sum(np.array(after) >= np.percentile(cpu, 99)))} at or above the p99")
    kinds = {
        "before linearize_once": lambda i: not i.converged,
        "relinearisation check (after)": lambda i: i.converged and i.relin_check,
        "window > 30 nodes (vision), other": lambda i: i.converged and not i.relin_check and i.nodes > 30,
        "window <= 30 nodes, other": lambda i: i.converged and not i.relin_check and i.nodes <= 30,
    }
    for name, sel in kinds.items():
        c = np.array([cpu[k] for k, i in enumerate(log) if sel(i)])
        re_ = [i.reeliminated for i in log if sel(i)]
        if len(c):
            print(f"    {name:36s} {len(c):4d} updates: median {np.median(c):.2f} ms, max {c.max():.2f} ms, "
                  f"{int(np.sum(c >= np.percentile(cpu, 99)))} at or above the p99; re-eliminated "
                  f"median {np.median(re_):.0f}")


#: (option, its value before, label before, label of the default): the A/B runs of ``_speed``
AB_CASES = (
    ("linearize_from_gate", False, "off (GTSAM linearises)", "on (default)"),
    ("vision_bias", False, "off (fixes white)", "on (default: W(k) per node)"),
    ("vision_bias_from_first_fix", False, "off (W on every node)", "on (default: W from a camera's first fix)"),
    ("relinearize_at_start", False, "off (ISAM2's partial check only)",
     "on (default: the first 10 updates relinearise every variable)"),
)


def _ab(name: str, before: object, label_b: str, label_a: str, sc, res) -> None:
    """Replay CPU (best of ``AB_PAIRS``) and update CPU (total, median, p99; medians over the
    pairs) with option ``name`` at ``before`` and at its default, interleaved."""
    default = getattr(FusionOptions(), name)
    runs: dict[bool, list[tuple[float, float, float, float]]] = {False: [], True: []}
    for _ in range(AB_PAIRS):
        for new in (False, True):
            c, fab = _replay(replace(FusionOptions(), **{name: default if new else before}), sc, res)
            s = evaluation.latency_summary(fab.update_cpu_ms)
            runs[new].append((c, sum(fab.update_cpu_ms) / 1e3, s["median"], s["p99"]))
    fig = {k: (min(r[0] for r in v), *np.median(np.array([r[1:] for r in v]), axis=0)) for k, v in runs.items()}
    width = max(len(label_b), len(label_a))
    for new, label in ((False, label_b), (True, label_a)):
        c, tot, med, p99 = fig[new]
        print(f"  A/B {name} {label:{width}s}: replay CPU {c:.2f} s best of {AB_PAIRS} "
              f"({', '.join(f'{r[0]:.2f}' for r in runs[new])}), update CPU total {tot:.3f} s, "
              f"median {med:.2f} ms, p99 {p99:.2f} ms")
    b, a = fig[False], fig[True]
    print(f"  A/B {name} ratio before/default: replay CPU {b[0] / a[0]:.2f}, update CPU total "
          f"{b[1] / a[1]:.2f}, median {b[2] / a[2]:.2f}, p99 {b[3] / a[3]:.2f} (load average "
          f"{os.getloadavg()[0]:.1f})")


def _vision_errors(res, sc):
    """Distances and (altitude, lateral) errors of the body position each vision fix implies."""
    R_NtoR = sc.runway.frame.R_NtoR
    cams = _cameras(sc)
    T_RtoN = gtsam.Pose3(gtsam.Rot3(R_NtoR.T), np.zeros(3))
    dist, err = [], []
    for v in (r for r in res.records if isinstance(r, VisionFix)):
        ext = cams[v.camera].extrinsics
        T_CtoR = gtsam.Pose3(gtsam.Rot3.Quaternion(*v.q_CtoR_wxyz), v.p_CinR_m)
        T_BtoN = T_RtoN.compose(T_CtoR).compose(mount_pose(ext.R_BtoC, ext.p_CinB_m).inverse())
        s = res.trajectory.state_at(v.t_ns)
        d = R_NtoR @ (np.asarray(T_BtoN.translation()) - s.p_BinN_m)
        dist.append(-(R_NtoR @ s.p_BinN_m)[2])
        err.append([-d[1], d[0]])
    return np.asarray(dist), np.asarray(err).reshape(-1, 2)


def _accuracy() -> None:
    sc = load_scenario("septfonds-gnss-loss")
    res = simulate(sc)
    truth = {t.t_ns: t for t in res.truth}
    R_NtoR = sc.runway.frame.R_NtoR
    rows: dict[str, tuple[np.ndarray, np.ndarray]] = {"raw vision": _vision_errors(res, sc)}
    filters = {"factor graph": NavigationFilter(FusionOptions(), sc.runway, res.metadata, _cameras(sc))}
    try:
        from fusion.ekf import EkfFilter, EkfOptions
        filters["EKF"] = EkfFilter(EkfOptions(), sc.runway, res.metadata, _cameras(sc))
    except ImportError:
        pass
    nees = None
    for name, f in filters.items():
        states, smoothed = [], []
        for r in res.records:
            for o in f.push(r):
                if isinstance(o, StateEstimate):
                    states.append(o)
                elif isinstance(o, SmoothedState):
                    smoothed.append(o)
        if name == "factor graph":
            smoothed += [o for o in f.finish() if isinstance(o, SmoothedState)]
            nees = evaluation.nees_summary(evaluation.pose_nees(smoothed, truth))
        dist, err = evaluation.errors(states, truth, R_NtoR)
        rows[name] = (dist, err[:, :2])
    print(f"accuracy: {sc.name} from {sc.start_distance_m:.0f} m (GNSS lost at 600 m), seed {sc.seed}; "
          "p95 |error| altitude / lateral, m")
    if nees is not None:
        print(f"  factor graph NEES (smoothed pose, 6 dof): mean {nees['mean']:.2f}, "
              f"inside the 95 % bounds {nees['inside_95_fraction']:.2f} ({nees['samples']} nodes)")
    print("  " + f"{'bin':>10}" + "".join(f"{name:>22}" for name in rows))
    for lo, hi in evaluation.DISTANCE_BINS_M:
        cells = []
        for dist, err in rows.values():
            sel = (dist >= lo) & (dist < hi)
            if sel.sum() == 0:
                cells.append(f"{'-':>22}")
            else:
                a, l = np.percentile(np.abs(err[sel]), 95, axis=0)
                cells.append(f"{a:10.3f} / {l:6.3f}    ")
        print("  " + f"{f'{lo:.0f}-{hi:.0f} m':>10}" + "".join(cells))


def _consistency() -> None:
    from scipy import stats

    sc = replace(load_scenario("septfonds-wide"), start_distance_m=400.0)
    per_seed, all_nees = [], []
    for seed in range(MC_SEEDS):
        res = simulate(sc, seed=seed)
        f = NavigationFilter(FusionOptions(), sc.runway, res.metadata, _cameras(sc))
        smoothed = []
        for r in res.records:
            smoothed += [o for o in f.push(r) if isinstance(o, SmoothedState)]
        smoothed += [o for o in f.finish() if isinstance(o, SmoothedState)]
        nees = evaluation.pose_nees(smoothed, {t.t_ns: t for t in res.truth})
        per_seed.append(float(np.mean(nees)))
        all_nees.extend(nees)
    n = len(all_nees)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * n) / n
    mean = float(np.mean(all_nees))
    print(f"consistency: {MC_SEEDS} seeds of {sc.name} from {sc.start_distance_m:.0f} m, {n} smoothed "
          f"nodes: mean NEES {mean:.2f}, 95 % bounds of the mean [{lo:.2f}, {hi:.2f}] -> "
          f"{'inside' if lo <= mean <= hi else 'OUTSIDE'}")
    print("  per seed: " + ", ".join(f"{m:.2f}" for m in per_seed))


def main() -> None:
    _speed()
    _accuracy()
    _consistency()


if __name__ == "__main__":
    main()
