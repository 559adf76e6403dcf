"""The factor-graph filter end to end: exact on noiseless data, order-independent, robust to bad
input, recovering from GTSAM failures; the replay command and its summary."""
import functools
import json
import logging
from dataclasses import replace

import gtsam
import numpy as np
import pytest
from hypothesis import Phase, given, settings, strategies as st

from datasets.errors import ConfigError
from datasets.frames import R_from_quat_wxyz, so3_log
from datasets.records import BaroSample, GnssFix, GnssFixType, ImuSample, VisionFix
from datasets.scenario import load_scenario
from datasets.simulator import simulate
from fusion.filter import NavigationFilter
from fusion.graph import V, X
from fusion.options import FusionOptions, load_fusion_options
from fusion.outputs import AidStatus, FilterEvent, SmoothedState, StateEstimate
from fusion.predicted import ImuOffset, predicted_model

NS = 1_000_000_000


def _scenario(distance_m, **kw):
    return replace(load_scenario("septfonds-wide"), start_distance_m=distance_m, **kw)


class _FailingUpdates:
    """A smoother whose every update raises as GTSAM does on an indeterminate system."""

    def __init__(self, smoother):
        self._smoother = smoother

    def __getattr__(self, name):
        return getattr(self._smoother, name)

    def update(self, *args):
        raise RuntimeError("Indeterminate linear system detected (injected)")


def _run(res, options=FusionOptions(), records=None):
    sc = res.scenario
    f = NavigationFilter(options, sc.runway, res.metadata, {c.camera.name: c.camera for c in sc.cameras})
    outs = []
    for r in (res.records if records is None else records):
        outs += f.push(r)
    f.tail = f.finish()  # the nodes still in the window at the end
    return f, outs + f.tail


def _errors(outputs, res, kind):
    truth = {t.t_ns: t for t in res.truth}
    dp, dth = [], []
    for o in outputs:
        if isinstance(o, kind) and o.t_ns in truth:
            tr = truth[o.t_ns]
            dp.append(np.linalg.norm(o.p_BinN_m - tr.p_BinN_m))
            dR = R_from_quat_wxyz(o.q_BtoN_wxyz).T @ R_from_quat_wxyz(tr.q_BtoN_wxyz)
            dth.append(np.degrees(np.linalg.norm(so3_log(dR))))
    return np.array(dp), np.array(dth)


def _smoothed_by_t(outs):
    return {o.t_ns: o for o in outs if isinstance(o, SmoothedState)}


@pytest.fixture(scope="module")
def noiseless():
    res = simulate(_scenario(400.0, noise=False))
    f, outs = _run(res)
    return res, f, outs


def _init_time(outs):
    ev = [o for o in outs if isinstance(o, FilterEvent) and o.kind == "initialised"]
    assert len(ev) == 1
    return ev[0].t_ns, ev[0].message


def test_noiseless_run_gives_the_truth_back(noiseless):
    res, f, outs = noiseless
    dp, dth = _errors(outs, res, SmoothedState)
    assert len(dp) > 60  # every grid node (on the IMU grid, so on a truth sample)
    assert dp.max() < 0.01 and dth.max() < 0.01
    t0, _ = _init_time(outs)
    late = [o for o in outs if isinstance(o, StateEstimate) and o.t_ns > t0 + 2 * NS]
    dp, dth = _errors(late, res, StateEstimate)
    assert len(dp) > 2000  # at IMU rate
    assert dp.max() < 0.01 and dth.max() < 0.01
    # everything was fused; nothing but the records before the first state was rejected
    for sensor, c in f.counts.items():
        assert set(c["rejected"]) <= {"before_initialisation"}, (sensor, c)
        assert c["fused"] > 0


def test_timeline_mirrors_the_smoother_window(noiseless):
    """The nodes the timeline keeps are exactly the keys GTSAM still holds, and the window stays
    bounded (lag + marginalisation block), so memory is flat over any replay length."""
    from fusion.graph import B, E, G, L, V, W, X, Z

    res, f, _ = noiseless
    keys = set(f.graph.smoother.timestamps())
    nodes = [n for n in f.timeline.nodes if n.committed]
    assert f.options.gnss_bias and f.options.ils_bias_states and f.options.vision_bias_states  # the defaults
    cams = range(len(res.scenario.cameras))
    assert keys == ({k(n.index) for n in nodes for k in (X, V, B, Z, G, L, E)}
                    | {W(n.index, j) for n in nodes for j in cams})
    span_s = (nodes[-1].t_ns - nodes[0].t_ns) / NS
    assert f.options.lag_s <= span_s <= f.options.smoother_lag_s
    assert len(f.timeline.imu) <= 200 * (f.options.smoother_lag_s + 0.2)


@pytest.mark.parametrize("attachment", ["split", "predict"])
def test_vision_bias_state_keeps_the_noiseless_run_exact(attachment):
    """``vision_bias``: a state W(k, camera) on every node (in the window like the others); on
    noiseless data it stays at zero and the estimate is still the truth, with the fixes on
    their own nodes (split) or attached through the IMU increment (predict). (Pose coupling:
    with key features this run is not exact with or without the state, 0.043 / 0.051 m split,
    0.112 / 0.116 m predict, decaying from the vision-only start.)"""
    from fusion.graph import W
    from fusion.options import Attachment

    res = simulate(_scenario(300.0, noise=False))
    f, outs = _run(res, FusionOptions(vision_bias=True, vision_attachment=Attachment(attachment)))
    keys = set(f.graph.smoother.timestamps())
    nodes = [n for n in f.timeline.nodes if n.committed]
    assert {W(n.index, 0) for n in nodes} <= keys
    dp, dth = _errors(outs, res, SmoothedState)
    assert len(dp) > 40 and dp.max() < 0.01 and dth.max() < 0.01
    assert f.counts["vision"]["fused"] > 50
    w = [f.graph.value(n).wb[0] for n in nodes]
    assert np.abs(w).max() < 0.05  # in units of the fixes' own sigmas


def test_noiseless_outputs_are_consistent_records(noiseless):
    res, f, outs = noiseless
    states = [o for o in outs if isinstance(o, StateEstimate)]
    t = [s.t_ns for s in states]
    assert t == sorted(t) and len(set(t)) == len(t)
    imu_t = {r.t_ns for r in res.records if isinstance(r, ImuSample)}
    assert set(t) <= imu_t
    assert all(s.node_t_ns <= s.t_ns for s in states)
    aids = [o for o in outs if isinstance(o, AidStatus) and o.fused and o.sensor == "vision"]
    assert aids and all(a.innovation.shape == (6,) and a.innovation_cov.shape == (6, 6) for a in aids)
    assert all(0.0 <= a.test_ratio < 1.0 for a in aids)
    assert all(a.arrival_t_ns > a.t_ns for a in aids)  # delayed, fused at the capture time
    assert np.median(f.output_ms) < 0.2


def test_gnss_absent_from_the_start_initialises_from_vision():
    res = simulate(_scenario(300.0, noise=False, gnss=None))
    f, outs = _run(res)
    t0, how = _init_time(outs)
    assert "vision" in how
    assert "gnss" not in f.counts
    dp, dth = _errors(outs, res, SmoothedState)
    assert len(dp) > 40 and dp.max() < 0.01 and dth.max() < 0.01


@functools.lru_cache(maxsize=1)
def _noisy_short():
    res = simulate(_scenario(230.0), seed=3)
    f, outs = _run(res)
    return res, f, outs


@pytest.fixture(scope="module")
def noisy_short():
    return _noisy_short()


def _shuffled_case(seed, options=FusionOptions(), reference=None):
    """Every measurement (after the first second, so that the initialisation is the same) is
    delayed by up to 1.2 s more; returns (reference filter, shuffled filter, shuffled outputs,
    largest position / attitude difference over the nodes still in the window)."""
    res, ref_f, _ = _noisy_short() if reference is None else reference
    rng = np.random.default_rng(seed)
    t_start = res.records[0].t_ns + NS  # keep the start (and so the initialisation) as it was

    def arrival(r):
        return getattr(r, "arrival_t_ns", r.t_ns)

    keyed = []
    for k, r in enumerate(res.records):
        a = arrival(r)
        if not isinstance(r, ImuSample) and r.t_ns > t_start:
            a += int(rng.uniform(0.0, 1.2) * NS)  # up to 1.2 s late, well inside the 2 s lag
        keyed.append((a, 0 if isinstance(r, ImuSample) else 1, k, r))
    keyed.sort(key=lambda x: x[:3])
    shuffled = [r for *_, r in keyed]
    assert shuffled != res.records
    f, outs = _run(res, options, records=shuffled)
    ref, got = _smoothed_by_t(ref_f.tail), _smoothed_by_t(f.tail)
    assert len(ref) >= 10  # the grid nodes of the window (more with split attachments)
    assert set(ref) == set(got)  # the same nodes: their times do not depend on arrival order
    dp = max(np.linalg.norm(ref[t].p_BinN_m - got[t].p_BinN_m) for t in ref)
    dth = max(np.degrees(np.linalg.norm(so3_log(
        R_from_quat_wxyz(ref[t].q_BtoN_wxyz).T @ R_from_quat_wxyz(got[t].q_BtoN_wxyz)))) for t in ref)
    assert not any(isinstance(o, AidStatus) and o.reason == "too_old" for o in outs)
    return ref_f, f, outs, dp, dth


@settings(max_examples=3, deadline=None, phases=[Phase.explicit, Phase.generate])
@given(seed=st.integers(0, 2**31 - 1))
def test_shuffled_arrival_within_the_lag_gives_the_same_estimate(seed):
    """Once all delayed measurements have arrived, the estimate of every node still in the
    window agrees with the in-order run. (Nodes that left the window earlier were published
    with the information available then, which the delays reduce: they are not compared.)"""
    _, _, _, dp, dth = _shuffled_case(seed)
    assert dp < 1e-3 and dth < 0.01, (dp, dth)


def test_shuffled_arrival_with_split_attachments_removes_and_splits_committed_intervals():
    """With GNSS and vision on nodes of their own, late fixes split IMU intervals already in
    GTSAM (factor removals); the estimate still agrees with the in-order run."""
    from fusion.options import Attachment

    opts = FusionOptions(gnss_attachment=Attachment.SPLIT, vision_attachment=Attachment.SPLIT)
    res = _noisy_short()[0]
    ref_f, ref_outs = _run(res, opts)
    ref_f, f, _, dp, dth = _shuffled_case(11, opts, (res, ref_f, ref_outs))
    assert dp < 1e-3 and dth < 0.01, (dp, dth)
    assert f.graph.removed_factors > 0  # late measurements split intervals already in GTSAM
    assert ref_f.graph.removed_factors < f.graph.removed_factors


def test_shuffled_arrival_with_the_vision_error_state_on_split_nodes():
    """``vision_bias`` with split vision: a late fix makes its node inside a committed interval,
    whose IMU, bias and W(k) random-walk factors are removed and replaced by the two halves';
    the estimate (and every node's W) still agrees with the in-order run."""
    from fusion.graph import W

    opts = FusionOptions(vision_bias=True, vision_bias_fraction=0.3, vision_bias_tau_s=10.0)
    res = _noisy_short()[0]
    ref_f, ref_outs = _run(res, opts)
    ref_f, f, _, dp, dth = _shuffled_case(5, opts, (res, ref_f, ref_outs))
    assert dp < 1e-3 and dth < 0.01, (dp, dth)
    assert f.graph.removed_factors > ref_f.graph.removed_factors
    nodes = [n for n in ref_f.timeline.nodes if n.committed]
    by_t = {n.t_ns: n for n in f.timeline.nodes if n.committed}
    assert {W(n.index, 0) for n in nodes} <= set(ref_f.graph.smoother.timestamps())
    dw = max(float(np.abs(ref_f.graph.value(n).wb[0] - f.graph.value(by_t[n.t_ns]).wb[0]).max())
             for n in nodes)
    # whitened units: a hundredth of the fix's own sigma (the 1 mm above is ~0.02 of a 5 cm
    # fix sigma at 200 m); measured 1.1e-3 with this seed
    assert dw < 0.01, dw


@functools.lru_cache(maxsize=1)
def _late_vision():
    """A noisy run whose vision fixes begin ~3.5 s after the initialisation (from GNSS)."""
    return simulate(_scenario(520.0), seed=3)


def _w_keys(f):
    return {k for k in f.graph.smoother.timestamps() if chr(k >> 56) == "w"}


def test_vision_error_state_from_the_first_fix_gives_the_estimate_of_the_state_on_every_node():
    """``vision_bias_from_first_fix`` (default): no ``W`` before the camera's first fused fix,
    then the chain with the prior the random walk reached since the initialisation; the
    smoothed and current states, and every vision fix's gate, equal those with ``W`` on every
    node from the start (nothing else acts on ``W`` before a fix, so the marginal is exact)."""
    from fusion.graph import W

    res = _late_vision()
    sc = res.scenario
    runs = {}
    for lazy in (False, True):
        # the same linearisation path for both (relinearize_at_start off): the two models are
        # equal, a forced relinearisation of slightly different iterates would differ by ~1 mm
        f = NavigationFilter(FusionOptions(vision_bias_from_first_fix=lazy, relinearize_at_start=False),
                             sc.runway, res.metadata,
                             {c.camera.name: c.camera for c in sc.cameras})
        outs, empty_checks = [], 0
        for k, r in enumerate(res.records):
            outs += f.push(r)
            if lazy and f.initialised and k % 100 == 0 and not any(
                    isinstance(o, AidStatus) and o.sensor == "vision" and o.fused for o in outs):
                assert not _w_keys(f), k  # no vision-error state before the first fix
                empty_checks += 1
        outs += f.finish()
        runs[lazy] = (f, outs)
        if lazy:
            assert empty_checks >= 5  # the run has a second or more without vision after the start
    (eager, e_outs), (lazy, l_outs) = runs[False], runs[True]
    assert lazy.counts["vision"]["fused"] > 50
    # at the end every node of the window is after the first fix: the same W keys as eager
    nodes = [n for n in lazy.timeline.nodes if n.committed]
    assert _w_keys(lazy) == {W(n.index, 0) for n in nodes} and len(_w_keys(eager)) == len(nodes)
    for kind in (SmoothedState, StateEstimate):
        a = [o for o in e_outs if isinstance(o, kind)]
        b = [o for o in l_outs if isinstance(o, kind)]
        assert [o.t_ns for o in a] == [o.t_ns for o in b] and len(a) > 50
        dp = max(float(np.abs(x.p_BinN_m - y.p_BinN_m).max()) for x, y in zip(a, b))
        dv = max(float(np.abs(x.v_BinN_mps - y.v_BinN_mps).max()) for x, y in zip(a, b))
        assert dp < 1e-6 and dv < 1e-6, (kind.__name__, dp, dv)  # measured ~1e-12
    # the updates' log (SmootherGraph.update_log, one entry per timed update): before the first
    # fix the eager window holds one W more per node, at the end the same keys
    le, ll = list(eager.graph.update_log), list(lazy.graph.update_log)
    assert len(le) == len(ll) == len(lazy.update_cpu_ms) == len(eager.update_cpu_ms)
    assert all(a.nodes == b.nodes and a.keys - b.keys == a.nodes and b.reeliminated <= a.reeliminated
               for a, b in zip(le[:20], ll[:20]))
    assert le[-1].keys == ll[-1].keys and sum(i.new_w for i in le) == 0
    assert not le[0].converged and le[-1].converged
    ga = [o for o in e_outs if isinstance(o, AidStatus) and o.sensor == "vision"]
    gb = [o for o in l_outs if isinstance(o, AidStatus) and o.sensor == "vision"]
    assert [(o.t_ns, o.fused) for o in ga] == [(o.t_ns, o.fused) for o in gb]
    np.testing.assert_allclose([o.test_ratio for o in gb], [o.test_ratio for o in ga], rtol=1e-6)


def test_each_camera_begins_its_own_vision_error_chain():
    """Two cameras (the same mount, the second's fixes copies of the first's from 3 s after its
    first fix): camera 1's W appears only from its own first fix, and the estimate equals that
    of W on every node for both cameras (1e-6 m)."""
    from fusion.graph import W

    res = _late_vision()
    sc = res.scenario
    cam = sc.cameras[0].camera
    fixes = [r for r in res.records if isinstance(r, VisionFix)]
    t_b = fixes[0].t_ns + 3 * NS
    copies = [replace(r, camera=cam.name + "_second", arrival_t_ns=r.arrival_t_ns + 1_000_000) for r in fixes if r.t_ns >= t_b]
    records = sorted(res.records + copies, key=lambda r: getattr(r, "arrival_t_ns", r.t_ns))  # stable
    runs = {}
    for lazy in (False, True):
        # the same linearisation path for both (relinearize_at_start off): the two models are
        # equal, a forced relinearisation of slightly different iterates would differ by ~1 mm
        f = NavigationFilter(FusionOptions(vision_bias_from_first_fix=lazy, relinearize_at_start=False),
                             sc.runway, res.metadata,
                             {cam.name: cam, cam.name + "_second": cam})  # numbers 0, 1 (sorted names)
        outs, seen = [], set()
        for k, r in enumerate(records):
            outs += f.push(r)
            if lazy and f.initialised and k % 50 == 0:
                cams = {(key & ((1 << 56) - 1)) % 16 for key in _w_keys(f)}
                seen.add(frozenset(cams))
        outs += f.finish()
        runs[lazy] = (f, outs)
    assert {frozenset(), frozenset({0}), frozenset({0, 1})} <= seen  # none, camera 0, both
    (eager, e_outs), (lazy, l_outs) = runs[False], runs[True]
    assert lazy.counts["vision"]["fused"] > len(fixes) + len(copies) // 2  # both cameras' fixes fused
    nodes = [n for n in lazy.timeline.nodes if n.committed]
    assert _w_keys(lazy) == {W(n.index, j) for n in nodes for j in (0, 1)} == _w_keys(eager)
    a = [o for o in e_outs if isinstance(o, SmoothedState)]
    b = [o for o in l_outs if isinstance(o, SmoothedState)]
    assert [o.t_ns for o in a] == [o.t_ns for o in b] and len(a) > 50
    assert max(float(np.abs(x.p_BinN_m - y.p_BinN_m).max()) for x, y in zip(a, b)) < 1e-6


def test_late_fixes_before_the_first_one_extend_the_vision_error_chain_back(monkeypatch):
    """Delayed arrival around the camera's first fixes: a fix older than the chain's first node
    arrives after it; the chain is extended back to the fix's node (W on committed nodes,
    random walks on committed intervals, the committed prior removed and re-added there). The
    estimate equals that of ``W`` on every node from the start fed the same arrival order (the
    same model: to 1e-6 m), and agrees with the in-order run as the other shuffled-arrival tests
    (within 5 mm here: seed 2 differs by 2.0 mm with ``W`` on every node too, the
    linearisation history of the GNSS start; the other seeds 0.3-0.4 mm)."""
    from fusion.graph import SmootherGraph, W

    extensions = []
    original = SmootherGraph.cover_vision_error

    def counted(self, timeline, node, j):
        start = self._w_start.get(j)
        if start is not None and node.t_ns < start:
            extensions.append((node.t_ns, start, self._w_prior[j][1] is not None))
        return original(self, timeline, node, j)

    monkeypatch.setattr(SmootherGraph, "cover_vision_error", counted)
    res = _late_vision()
    # one linearisation path (relinearize_at_start off) for the model-equality checks below
    opts = FusionOptions(relinearize_at_start=False)
    ref_f, ref_outs = _run(res, opts)
    assert not extensions  # in order: the first fix begins the chain, nothing older comes
    for seed in (1, 2, 3):
        ref_f, f, outs, dp, dth = _shuffled_case(seed, opts, (res, ref_f, ref_outs))
        assert dp < 5e-3 and dth < 0.01, (seed, dp, dth)
        nodes = [n for n in ref_f.timeline.nodes if n.committed]
        by_t = {n.t_ns: n for n in f.timeline.nodes if n.committed}
        dw = max(float(np.abs(ref_f.graph.value(n).wb[0] - f.graph.value(by_t[n.t_ns]).wb[0]).max())
                 for n in nodes)
        assert dw < 0.05, dw  # 0.02 with seed 2 (as with W on every node), else < 0.01
        assert _w_keys(f) == {W(n.index, 0) for n in by_t.values()}
        n_ext = len(extensions)
        _, e, e_outs, _, _ = _shuffled_case(seed, replace(opts, vision_bias_from_first_fix=False),
                                            (res, ref_f, ref_outs))
        assert len(extensions) == n_ext  # W on every node: never extended
        a = [o for o in e_outs if isinstance(o, SmoothedState)]
        b = [o for o in outs if isinstance(o, SmoothedState)]
        assert [o.t_ns for o in a] == [o.t_ns for o in b] and len(a) > 50
        assert max(float(np.abs(x.p_BinN_m - y.p_BinN_m).max()) for x, y in zip(a, b)) < 1e-6
        e_by_t = {n.t_ns: n for n in e.timeline.nodes if n.committed}
        assert max(float(np.abs(e.graph.value(e_by_t[t]).wb[0] - f.graph.value(n).wb[0]).max())
                   for t, n in by_t.items()) < 1e-6
    assert extensions, "no late fix before the chain's first node in these seeds"
    assert any(committed for *_, committed in extensions)  # a committed prior was moved back


def test_bad_input_is_rejected_counted_and_logged(noisy_short, caplog):
    res, _, _ = noisy_short
    sc = res.scenario
    f = NavigationFilter(FusionOptions(), sc.runway, res.metadata, {c.camera.name: c.camera for c in sc.cameras})
    recs = res.records
    half = len(recs) // 2
    for r in recs[:half]:
        f.push(r)
    clock = f.clock_ns
    fix = next(r for r in reversed(recs[:half]) if isinstance(r, GnssFix))
    old = replace(fix, t_ns=clock - 3 * NS, arrival_t_ns=clock)
    factors_before = len(f.graph.batch.factors)
    with caplog.at_level(logging.INFO, logger="runwaynav.fusion"):
        st_old = f.push(old)
    assert [(s.sensor, s.reason) for s in st_old if isinstance(s, AidStatus)] == [
        ("gnss", "too_old"), ("gnss_velocity", "too_old")]
    assert "too_old" in caplog.text
    assert len(f.graph.batch.factors) == factors_before  # never given to GTSAM
    cases = {
        "duplicate": replace(fix),
        "ahead_of_imu": replace(fix, t_ns=clock + 5 * NS, arrival_t_ns=clock + 5 * NS),
        "flag_down": replace(fix, fix_type=GnssFixType.NO_FIX, t_ns=clock - 50_000_000, arrival_t_ns=clock),
        "bad_value": replace(fix, lat_deg=fix.lat_deg + 40.0, t_ns=clock - 40_000_000, arrival_t_ns=clock),
        "unknown_camera": replace(next(r for r in recs if isinstance(r, VisionFix)), camera="nope"),
        "imu_time_backwards": ImuSample(clock - 10_000_000, np.zeros(3), np.zeros(3)),
        "imu_duplicate": ImuSample(clock, np.zeros(3), np.zeros(3)),
        "unsupported_record": object(),
    }
    for reason, rec in cases.items():
        st = [s for s in f.push(rec) if isinstance(s, AidStatus)]
        assert st and all(not s.fused for s in st), reason
        assert st[0].reason == reason, (reason, st[0])
    assert f.counts["gnss"]["rejected"]["too_old"] == 1
    assert f.counts["gnss"]["rejected"]["duplicate"] == 1
    assert f.counts["imu"]["rejected"]["imu_time_backwards"] == 1
    # and the filter carries on as before
    for r in recs[half:]:
        f.push(r)
    tail = f.finish()
    dp, _ = _errors(tail, res, SmoothedState)
    assert len(dp) and dp.max() < 2.0


def test_baro_ahead_of_the_imu_waits_then_fuses(noiseless):
    res, _, _ = noiseless
    sc = res.scenario
    f = NavigationFilter(FusionOptions(), sc.runway, res.metadata, {c.camera.name: c.camera for c in sc.cameras})
    recs = [r for r in res.records if not isinstance(r, BaroSample)]
    baros = [r for r in res.records if isinstance(r, BaroSample)]
    k = len(recs) // 3
    for r in recs[:k]:
        f.push(r)
    early = [b for b in baros if b.t_ns > f.clock_ns][:5]  # pushed before the IMU reaches them
    for b in early:
        assert not [o for o in f.push(b) if isinstance(o, AidStatus)]  # waiting, no verdict yet
    assert len(f.pending) == 5
    outs = []
    for r in recs[k:k + 400]:
        outs += f.push(r)
    fused = [o for o in outs if isinstance(o, AidStatus) and o.sensor == "baro"]
    assert [o.t_ns for o in fused] == [b.t_ns for b in early] and all(o.fused for o in fused)
    assert len(f.pending) == 0


def test_gtsam_exception_is_reported_and_the_smoother_recovers(noiseless, monkeypatch):
    res, _, _ = noiseless
    sc = res.scenario
    f = NavigationFilter(FusionOptions(), sc.runway, res.metadata, {c.camera.name: c.camera for c in sc.cameras})
    recs = res.records
    third = len(recs) // 3
    outs = []
    for r in recs[:third]:
        outs += f.push(r)
    f.graph.smoother = _FailingUpdates(f.graph.smoother)
    for r in recs[third:]:
        outs += f.push(r)
    outs += f.finish()
    resets = [o for o in outs if isinstance(o, FilterEvent) and o.kind == "smoother_reset"]
    assert resets and "injected" in resets[0].message and "restarted" in resets[0].message
    assert sum(c["rejected"].get("smoother_error", 0) for c in f.counts.values()) > 0
    t_fail = resets[0].t_ns
    later = [o for o in outs if isinstance(o, StateEstimate) and o.t_ns > t_fail + 2 * NS]
    dp, dth = _errors(later, res, StateEstimate)
    assert len(dp) > 1000 and dp.max() < 0.01 and dth.max() < 0.01


def test_a_failed_update_with_the_first_vision_fix_drops_its_vision_error_chain():
    """The update carrying a camera's first fix (the chain's prior) fails: the restart drops the
    chain with the batch's factors (its fixes are counted ``smoother_error``); the next fix
    begins it again, with the prior propagated from the initialisation, and the run stays
    exact (noiseless) with W from that fix on."""
    from fusion.graph import W

    res = simulate(_scenario(520.0, noise=False))
    sc = res.scenario
    f = NavigationFilter(FusionOptions(), sc.runway, res.metadata, {c.camera.name: c.camera for c in sc.cameras})
    outs, recs, k = [], res.records, 0
    while not (f.initialised and f.graph.batch.w_priors):
        outs += f.push(recs[k])
        k += 1
    assert not _w_keys(f)  # the first fix is queued, nothing of W in the smoother yet
    f.graph.smoother = _FailingUpdates(f.graph.smoother)
    while not any(isinstance(o, FilterEvent) and o.kind == "smoother_reset" for o in outs):
        outs += f.push(recs[k])
        k += 1
    assert "restarted" in [o for o in outs if isinstance(o, FilterEvent) and o.kind == "smoother_reset"][0].message
    assert not f.graph._w_start and not _w_keys(f)  # the chain went with the failed batch
    assert f.counts["vision"]["rejected"].get("smoother_error", 0) >= 1
    t_fail = f.clock_ns
    for r in recs[k:]:
        outs += f.push(r)
    outs += f.finish()
    nodes = [n for n in f.timeline.nodes if n.committed]
    assert _w_keys(f) == {W(n.index, 0) for n in nodes}  # begun again by the later fixes
    assert f.graph._w_ref[0][0] == _init_time(outs)[0]  # its reference: still the initialisation
    assert f.counts["vision"]["fused"] > 50
    later = [o for o in outs if isinstance(o, StateEstimate) and o.t_ns > t_fail + 2 * NS]
    dp, dth = _errors(later, res, StateEstimate)
    assert len(dp) > 1000 and dp.max() < 0.01 and dth.max() < 0.01


def _fd(fun, x0, retract, dim, eps=1e-6):
    cols = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = eps
        cols.append((fun(retract(x0, d)) - fun(retract(x0, -d))) / (2 * eps))
    return np.array(cols).T


def test_predicted_factor_state_and_jacobians():
    from fusion.factors.baro import baro_model
    from fusion.factors.gnss import gnss_position_model

    params = gtsam.PreintegrationParams.MakeSharedD(9.81)
    b_hat = gtsam.imuBias.ConstantBias(np.array([0.02, -0.01, 0.03]), np.array([1e-3, 0, -2e-3]))
    pim = gtsam.PreintegratedImuMeasurements(params, b_hat)
    for k in range(30):
        pim.integrateMeasurement(np.array([0.5 + 0.01 * k, 0.2, -9.7]), np.array([0.02, -0.05, 0.1]), 0.005)
    g = np.array([0, 0, 9.81])
    off = ImuOffset.from_pim(pim, g)
    R_a = gtsam.Rot3.RzRyRx(0.1, -0.05, 1.2).matrix()
    p_a, v_a = np.array([10.0, -400.0, -30.0]), np.array([5.0, 24.0, 1.3])
    # exact at the bias estimate: GTSAM's own prediction
    nav = pim.predict(gtsam.NavState(gtsam.Rot3(R_a), p_a, v_a), b_hat)
    R_m, p_m, *_ = off.predict(R_a, p_a, v_a, b_hat.accelerometer())
    np.testing.assert_allclose(p_m, nav.position(), atol=1e-9)
    np.testing.assert_allclose(R_m, nav.attitude().matrix(), atol=1e-9)
    lever = np.array([0.3, -0.2, 0.5])

    def model(R, p, zb):
        h, J = gnss_position_model(R, p, lever)  # a model using attitude and position
        hb, Jb, Jz = baro_model(R, p, zb)
        return np.append(h, hb), np.vstack([J, Jb]), np.vstack([np.zeros((3, 1)), Jz])

    ba = np.asarray(b_hat.accelerometer()) + np.array([0.01, 0.02, -0.01])
    h0, jac = predicted_model(off, model, R_a, p_a, v_a, ba, 0.7)

    def retract_pose(x, d):
        R, p = x
        return R @ gtsam.Rot3.Expmap(d[:3]).matrix(), p + R @ d[3:]

    Jx = _fd(lambda x: predicted_model(off, model, x[0], x[1], v_a, ba, 0.7)[0], (R_a, p_a), retract_pose, 6)
    Jv = _fd(lambda v: predicted_model(off, model, R_a, p_a, v, ba, 0.7)[0], v_a, lambda x, d: x + d, 3)
    Jb = _fd(lambda b: predicted_model(off, model, R_a, p_a, v_a, b[:3], 0.7)[0],
             np.append(ba, np.zeros(3)), lambda x, d: x + d, 6)
    np.testing.assert_allclose(jac["x"], Jx, atol=1e-6)
    np.testing.assert_allclose(jac["v"], Jv, atol=1e-6)
    np.testing.assert_allclose(jac["b"], Jb, atol=1e-6)


def test_predicted_nav_model_state_and_jacobians():
    """Vector models that also read the velocity at the capture time (GNSS velocity) and an
    additive sensor-error state: prediction exact at the bias estimate, chain rule against
    finite differences, and the factor's Jacobians are the model's."""
    from fusion.factors.gnss import gnss_position_model, gnss_velocity_model
    from fusion.predicted import predicted_nav_factor, predicted_nav_model

    params = gtsam.PreintegrationParams.MakeSharedD(9.81)
    b_hat = gtsam.imuBias.ConstantBias(np.array([0.02, -0.01, 0.03]), np.array([1e-3, 0, -2e-3]))
    pim = gtsam.PreintegratedImuMeasurements(params, b_hat)
    for k in range(40):
        pim.integrateMeasurement(np.array([0.5 + 0.01 * k, 0.2, -9.7]), np.array([0.02, -0.05, 0.1]), 0.005)
    off = ImuOffset.from_pim(pim, np.array([0, 0, 9.81]))
    R_a = gtsam.Rot3.RzRyRx(0.1, -0.05, 1.2).matrix()
    p_a, v_a = np.array([10.0, -400.0, -30.0]), np.array([5.0, 24.0, 1.3])
    lever, omega = np.array([0.3, -0.2, 0.5]), np.array([0.01, 0.03, -0.02])
    nav = pim.predict(gtsam.NavState(gtsam.Rot3(R_a), p_a, v_a), b_hat)

    def model(R, p, v, s):
        hp, Jp = gnss_position_model(R, p, lever)
        hv, Jvx, Jvv = gnss_velocity_model(R, v, omega, lever)
        J_v = np.vstack([np.zeros((3, 3)), Jvv])
        return np.append(hp + s, hv), np.vstack([Jp, Jvx]), J_v, np.vstack([np.eye(3), np.zeros((3, 3))])

    h0, _ = predicted_nav_model(off, model, R_a, p_a, v_a, np.asarray(b_hat.accelerometer()), np.zeros(3))
    np.testing.assert_allclose(h0[:3], nav.position() + nav.attitude().matrix() @ lever, atol=1e-9)
    np.testing.assert_allclose(h0[3:], gnss_velocity_model(nav.attitude().matrix(), nav.velocity(), omega, lever)[0],
                               atol=1e-9)
    ba, s0 = np.asarray(b_hat.accelerometer()) + np.array([0.01, 0.02, -0.01]), np.array([0.3, -0.2, 0.1])
    _, jac = predicted_nav_model(off, model, R_a, p_a, v_a, ba, s0)

    def retract_pose(x, d):
        R, p = x
        return R @ gtsam.Rot3.Expmap(d[:3]).matrix(), p + R @ d[3:]

    Jx = _fd(lambda x: predicted_nav_model(off, model, x[0], x[1], v_a, ba, s0)[0], (R_a, p_a), retract_pose, 6)
    Jv = _fd(lambda v: predicted_nav_model(off, model, R_a, p_a, v, ba, s0)[0], v_a, lambda x, d: x + d, 3)
    Jb = _fd(lambda b: predicted_nav_model(off, model, R_a, p_a, v_a, b[:3], s0)[0],
             np.append(ba, np.zeros(3)), lambda x, d: x + d, 6)
    Js = _fd(lambda s: predicted_nav_model(off, model, R_a, p_a, v_a, ba, s)[0], s0, lambda x, d: x + d, 3)
    for name, J in (("x", Jx), ("v", Jv), ("b", Jb), ("s", Js)):
        np.testing.assert_allclose(jac[name], J, atol=1e-6, err_msg=name)
    keys = [gtsam.symbol(c, 3) for c in "xvbg"]
    z = h0 + 0.1
    f = predicted_nav_factor(*keys, off, model, z, gtsam.noiseModel.Isotropic.Sigma(6, 1.0))
    vals = gtsam.Values()
    vals.insert(keys[0], gtsam.Pose3(gtsam.Rot3(R_a), p_a))
    vals.insert(keys[1], v_a)
    vals.insert(keys[2], gtsam.imuBias.ConstantBias(ba, np.zeros(3)))
    vals.insert(keys[3], s0)
    A, b = f.linearize(vals).jacobian()
    np.testing.assert_allclose(A, np.hstack([jac["x"], jac["v"], jac["b"], jac["s"]]), atol=1e-9)
    np.testing.assert_allclose(-b, predicted_nav_model(off, model, R_a, p_a, v_a, ba, s0)[0] - z, atol=1e-9)


def test_linearized_once_factor_is_the_first_order_model_at_the_estimate(noiseless):
    """``linearize_once``: the C++ LinearContainerFactor has the Python factor's Jacobian and
    error at the linearisation point, and its error stays within second order of the
    nonlinear one nearby."""
    from fusion.factors.gnss import gnss_velocity_factor

    res, f, _ = noiseless
    g = f.graph
    node = [n for n in f.timeline.nodes if n.committed][-3]
    v = g.value(node)
    z = np.asarray(v.vel) + np.array([0.2, -0.1, 0.05])
    lever = np.array([0.5, -1.0, -0.3])
    nl = gnss_velocity_factor(X(node.index), V(node.index), z, np.array([0.02, 0.05, -0.1]), lever,
                              gtsam.noiseModel.Isotropic.Sigma(3, 0.1))
    lin = g.linearized(nl)
    vals = gtsam.Values()
    vals.insert(X(node.index), v.pose)
    vals.insert(V(node.index), np.asarray(v.vel))
    assert lin.error(vals) == pytest.approx(nl.error(vals), rel=1e-12)
    A1, b1 = lin.linearize(vals).jacobian()
    A2, b2 = nl.linearize(vals).jacobian()
    np.testing.assert_allclose(A1, A2, atol=1e-12)
    np.testing.assert_allclose(b1, b2, atol=1e-12)
    moved = gtsam.Values()
    d = np.array([1e-3, -2e-3, 1e-3, 0.01, 0.02, -0.01])
    moved.insert(X(node.index), v.pose.retract(d))
    moved.insert(V(node.index), np.asarray(v.vel) + 0.01)
    assert abs(lin.error(moved) - nl.error(moved)) < 1e-4 * nl.error(vals)
    # only plain Gaussian Python factors are frozen: robust weights must keep iterating
    assert isinstance(g._measurement_factor(nl, True), gtsam.LinearContainerFactor)
    assert g._measurement_factor(nl, False) is nl
    huber = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                           gtsam.noiseModel.Isotropic.Sigma(3, 0.1))
    robust = gnss_velocity_factor(X(node.index), V(node.index), z, np.array([0.02, 0.05, -0.1]), lever, huber)
    assert g._measurement_factor(robust, True) is robust


def test_options_from_toml(tmp_path):
    good = tmp_path / "fusion.toml"
    good.write_text('lag_s = 3.0\nvision_coupling = "key-features"\n[gnss]\nrobust = "huber"\n'
                    '[imu]\ngrade = "tactical"\n')
    o = load_fusion_options(good)
    assert o.lag_s == 3.0 and o.vision_coupling.value == "key-features"
    assert o.gnss.robust.value == "huber" and o.imu.grade == "tactical"
    more = tmp_path / "more.toml"
    more.write_text('gnss_attachment = "split"\nvision_attachment = "predict"\nexposure_nodes = true\n'
                    'vision_bias = true\nvision_bias_fraction = 0.3\nvision_bias_tau_s = 20.0\n'
                    'linearize_once = false\nlinearize_once_rotation_sigma_deg = 2.0\n'
                    'linearize_from_gate = false\n')
    o = load_fusion_options(more)
    assert (o.gnss_attachment.value, o.vision_attachment.value, o.exposure_nodes) == ("split", "predict", True)
    assert o.vision_bias_states and (o.vision_bias_fraction, o.vision_bias_tau_s) == (0.3, 20.0)
    assert not o.linearize_once and o.linearize_once_rotation_sigma_deg == 2.0
    assert not o.linearize_from_gate and FusionOptions().linearize_from_gate
    per = tmp_path / "per_component.toml"
    per.write_text("vision_bias = true\nvision_bias_fraction = [0.7, 0.2, 0.4, 0.1, 0.2, 0.2]\n")
    o = load_fusion_options(per)
    assert o.vision_bias_fraction == (0.7, 0.2, 0.4, 0.1, 0.2, 0.2)
    np.testing.assert_array_equal(o.vision_bias_rho, [0.7, 0.2, 0.4, 0.1, 0.2, 0.2])
    for text, key in (("lagg_s = 1\n", "lagg_s"), ("[baro]\ngate_sigma = -1\n", "baro.gate_sigma"),
                      ("node_spacing_s = 1.5\n", "node_spacing_s"), ('[imu]\ngrade = "magic"\n', "imu.grade"),
                      ("vision_bias_fraction = 1.0\n", "vision_bias_fraction"),
                      ("vision_bias_fraction = [0.3, 0.3]\n", "vision_bias_fraction"),
                      ("vision_bias_fraction = [0.3, 0.3, 0.3, 0.3, 0.3, 1.5]\n", "vision_bias_fraction"),
                      ('gnss_attachment = "glue"\n', "gnss_attachment")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(ConfigError) as exc:
            load_fusion_options(bad)
        assert key in str(exc.value) and str(bad) in str(exc.value)


def test_replay_command_writes_mcap_and_summary(tmp_path, capsys):
    from datasets.logs import open_log
    from runwaynav.cli import main

    res = simulate(_scenario(220.0), seed=11)
    log = res.write_mcap(tmp_path / "run.mcap")
    out, js = tmp_path / "result.mcap", tmp_path / "summary.json"
    assert main(["replay", str(log), "--out", str(out), "--json", str(js)]) == 0
    s = json.loads(js.read_text())
    assert set(s) == {"bins", "nees", "measurements", "realtime_factor", "update_ms", "output_ms",
                      "estimator", "vision_coupling"}
    assert s["estimator"] == "graph" and s["vision_coupling"] == "pose"
    assert {"mean", "inside_95_fraction"} <= set(s["nees"]) and np.isfinite(s["nees"]["mean"])
    assert s["nees"]["samples"] >= 5  # one per second of flight
    b = next(b for b in s["bins"] if b["bin_m"] == [100.0, 200.0])
    assert b["samples"] > 100
    for axis in ("altitude_m", "lateral_m", "longitudinal_m", "yaw_deg", "pitch_deg", "roll_deg"):
        assert set(b[axis]) == {"bias", "std", "p95"} and b[axis]["p95"] >= 0
    assert b["altitude_m"]["p95"] < 1.0
    assert s["measurements"]["vision"]["fused"] > 50 and "rejected" in s["measurements"]["gnss"]
    assert s["realtime_factor"] > 1 and s["update_ms"]["p99"] >= s["update_ms"]["median"] > 0
    with open_log(out) as r:
        topics = r.summary().other_counts
    assert topics["/fusion/state"] > 1000 and topics["/fusion/state/pose"] == topics["/fusion/state"]
    assert topics["/fusion/aid/vision"] > 50 and "/fusion/smoothed" in topics and "/fusion/events" in topics
    assert "replay" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("lag_s = 'long'\n")
    assert main(["replay", str(log), "--out", str(out), "--config", str(bad)]) == 2
    assert "lag_s" in capsys.readouterr().err


@settings(max_examples=4, deadline=None, phases=[Phase.explicit, Phase.generate])
@given(seed=st.integers(0, 2**31 - 1))
def test_mangled_streams_never_raise(seed):
    """Records dropped, duplicated, delayed past the window, sent early, with absurd values: the
    filter answers with statuses, never a traceback, and its estimates stay finite."""
    res, _, _ = _noisy_short()
    rng = np.random.default_rng(seed)
    recs = []
    for r in res.records:
        u = rng.uniform()
        if u < 0.05:
            continue  # dropped
        recs.append(r)
        if u > 0.97:
            recs.append(r)  # duplicated
        elif not isinstance(r, ImuSample) and 0.90 < u <= 0.97:
            shift = int(rng.uniform(-4.0, 2.0) * NS)  # captured much earlier / later
            t = max(r.t_ns + shift, 0)
            if hasattr(r, "arrival_t_ns"):
                recs.append(replace(r, t_ns=t, arrival_t_ns=max(t, r.arrival_t_ns)))
            else:
                recs.append(replace(r, t_ns=t))
        elif isinstance(r, GnssFix) and u < 0.1:
            recs.append(replace(r, t_ns=r.t_ns + 1, height_m=r.height_m + 5e4, h_acc_m=1e-6))
    f, outs = _run(res, records=recs)
    states = [o for o in outs if isinstance(o, StateEstimate)]
    assert states and all(np.all(np.isfinite(s.p_BinN_m)) for s in states)
    reasons = {o.reason for o in outs if isinstance(o, AidStatus) and not o.fused}
    assert "duplicate" in reasons or "imu_duplicate" in reasons


def test_camera_extrinsic_correction_recovers_a_mount_error(noiseless):
    """The filter is told the camera looks 0.3 deg higher than it does: without the correction
    state the attitude follows the wrong mount; with it the mount error is estimated."""
    from datasets.camera import Camera, CameraExtrinsics
    from datasets.frames import mount_from_R_BtoC

    res, _, _ = noiseless
    sc = res.scenario
    cam = sc.cameras[0].camera
    roll, pitch, yaw = np.degrees(mount_from_R_BtoC(cam.extrinsics.R_BtoC))
    wrong = Camera(cam.name, cam.intrinsics,
                   CameraExtrinsics.from_mount_deg(roll, pitch + 0.3, yaw, p_CinB_m=cam.extrinsics.p_CinB_m))
    final = {}
    for corr in (False, True):
        f = NavigationFilter(FusionOptions(camera_extrinsic_correction=corr), sc.runway, res.metadata,
                             {cam.name: wrong})
        outs = []
        for r in res.records:
            outs += f.push(r)
        tail = f.finish()
        assert not [o for o in outs + tail if isinstance(o, FilterEvent) and o.kind == "smoother_reset"]
        _, dth = _errors(tail, res, SmoothedState)
        final[corr] = (dth.max(), f.camera_corrections())
    assert final[False][0] > 0.25 and final[False][1] == {}
    assert final[True][0] < 0.05
    R_corr, t_corr = final[True][1][cam.name]
    assert abs(np.degrees(np.linalg.norm(so3_log(R_corr))) - 0.3) < 0.05
    assert np.linalg.norm(t_corr) < 0.01


def test_stacked_predicted_factor_equals_one_factor_per_term():
    """The filter stacks the predicted scalar measurements of one anchor (baro, localizer,
    glide slope) into one factor: same error and Gauss-Newton system as one factor per term."""
    from fusion.factors.baro import baro_model
    from fusion.factors.ils import glideslope_model, localizer_model
    from fusion.predicted import PredictedTerm, predicted_factor, predicted_group_factor

    sc = load_scenario("septfonds-wide")
    ils, R_NR = sc.runway.ils, np.asarray(sc.runway.frame.R_NtoR)
    lever = np.array([0.3, -0.2, 0.5])
    rng = np.random.default_rng(3)
    params = gtsam.PreintegrationParams.MakeSharedD(9.81)
    g = np.array([0, 0, 9.81])
    xk, vk, bk = gtsam.symbol("x", 1), gtsam.symbol("v", 1), gtsam.symbol("b", 1)
    zk, lk, ek = gtsam.symbol("z", 1), gtsam.symbol("l", 1), gtsam.symbol("e", 1)

    def ils_model(model):
        return lambda R, p, b: (np.array([model(ils, R_NR, R, p, lever)[0] + b]),
                                model(ils, R_NR, R, p, lever)[1], np.ones((1, 1)))

    terms = []
    for k, (model, key) in enumerate([(baro_model, zk), (ils_model(localizer_model), lk),
                                      (baro_model, zk), (ils_model(glideslope_model), ek),
                                      (ils_model(localizer_model), None)]):
        b_hat = gtsam.imuBias.ConstantBias(rng.normal(size=3) * 0.02, rng.normal(size=3) * 1e-3)
        pim = gtsam.PreintegratedImuMeasurements(params, b_hat)
        for _ in range(5 + 7 * k):
            pim.integrateMeasurement(np.array([0.5, 0.2, -9.7]) + rng.normal(size=3) * 0.1,
                                     rng.normal(size=3) * 0.05, 0.005)
        sigma = [0.5, 2e-3, 0.4, 3e-3, 1e-3][k]
        z = np.array([rng.normal() * (30 if model is baro_model else 0.01)])
        terms.append(PredictedTerm(xk, vk, bk, key, ImuOffset.from_pim(pim, g), model, z,
                                   gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma]))))
    terms[-1] = PredictedTerm(xk, vk, bk, None, terms[-1].offset,
                              lambda R, p, b: (np.array([localizer_model(ils, R_NR, R, p, lever)[0]]),
                                               localizer_model(ils, R_NR, R, p, lever)[1], None),
                              terms[-1].z, terms[-1].noise)
    stacked = predicted_group_factor(terms)
    singles = gtsam.NonlinearFactorGraph()
    for t in terms:
        singles.add(predicted_factor(t.x_key, t.v_key, t.b_key, t.z_key, t.offset, t.model, t.z, t.noise))
    one = gtsam.NonlinearFactorGraph()
    one.add(stacked)
    for _ in range(5):
        vals = gtsam.Values()
        p = R_NR.T @ np.array([rng.normal() * 20, -60.0 + rng.normal() * 10, -1200.0 + rng.normal() * 100])
        vals.insert(xk, gtsam.Pose3(gtsam.Rot3.RzRyRx(*(rng.normal(size=3) * 0.1)), p))
        vals.insert(vk, rng.normal(size=3) * 20)
        vals.insert(bk, gtsam.imuBias.ConstantBias(rng.normal(size=3) * 0.05, rng.normal(size=3) * 1e-3))
        for key in (zk, lk, ek):
            vals.insert(key, rng.normal(size=1) * 0.01)
        assert one.error(vals) == pytest.approx(singles.error(vals), rel=1e-10)
        ordering = gtsam.Ordering()
        for key in (xk, vk, bk, zk, lk, ek):
            ordering.push_back(key)
        H1, g1 = one.linearize(vals).hessian(ordering)
        H2, g2 = singles.linearize(vals).hessian(ordering)
        np.testing.assert_allclose(H1, H2, rtol=1e-9, atol=1e-9 * np.abs(H2).max())
        np.testing.assert_allclose(g1, g2, rtol=1e-9, atol=1e-9 * np.abs(g2).max())


def _toy_thresholds():
    return {"a": np.array([0.5, 0.5]), "q": np.array([np.inf])}


@pytest.mark.parametrize("seed", [0, 1])
def test_fixed_lag_isam2_equals_the_batch_solution_of_a_linear_chain(seed):
    """``FixedLagIsam2`` (time-ordered elimination, ``marginalizeLeaves`` without
    re-elimination) on a linear-Gaussian chain: nodes of two keys (``a`` Vector2, ``q``
    Vector1), random walks between consecutive nodes, measurements on nodes up to four steps
    old, nodes inserted between committed ones (the interval factors removed and replaced:
    the splits of ``fusion.timeline``), marginalisation every update. Marginalisation is exact
    for a linear model, so the estimates and marginal covariances of the keys still in the
    window equal the batch solution of every factor ever added; no update breaks the
    ordering invariant (``OrderingError``)."""
    from fusion.graph import FixedLagIsam2

    rng = np.random.default_rng(seed)
    th = _toy_thresholds()
    p = gtsam.ISAM2Params()
    m = gtsam.ISAM2ThresholdMap()
    for c, v in th.items():
        m.insert((c, v))
    p.setRelinearizeThreshold(m)
    p.relinearizeSkip = 3
    p.setFactorization("QR")
    p.findUnusedFactorSlots = True
    sm = FixedLagIsam2(1.0, p, th)
    A = lambda i: gtsam.symbol("a", i)  # noqa: E731
    Q = lambda i: gtsam.symbol("q", i)  # noqa: E731
    walk2, walk1 = gtsam.noiseModel.Isotropic.Sigma(2, 0.3), gtsam.noiseModel.Isotropic.Sigma(1, 0.2)
    meas2, meas1 = gtsam.noiseModel.Isotropic.Sigma(2, 0.5), gtsam.noiseModel.Isotropic.Sigma(1, 0.4)
    everything = gtsam.NonlinearFactorGraph()  # every factor ever added, removals undone
    removed: set[int] = set()  # indices in `everything` of removed factors
    nodes: list[tuple[int, int]] = []  # (time ns, index), time order
    slots: dict[tuple[int, int], tuple[int, int, list[int]]] = {}  # interval -> (everything idx, n, slots)
    counter = 0

    def between(i, j, dt):
        return [gtsam.BetweenFactorVector(A(i), A(j), np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, 0.3 * dt ** 0.5)),
                gtsam.BetweenFactorVector(Q(i), Q(j), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 0.2 * dt ** 0.5))]

    def commit(factors, new_nodes, removals, interval_keys):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps, times = {}, {}
        for f in factors:
            g.add(f)
        for t, i in new_nodes:
            v.insert(A(i), rng.normal(size=2))
            v.insert(Q(i), rng.normal(size=1))
            for k in (A(i), Q(i)):
                stamps[k] = t / NS
                times[k] = t
        first = everything.size()
        for f in factors:
            everything.add(f)
        sm.update(g, v, stamps, removals, times)
        new_slots = list(sm.getISAM2Result().getNewFactorsIndices())
        for iv, (off, n) in interval_keys.items():
            slots[iv] = (first + off, n, new_slots[off:off + n])

    # first node with a prior
    nodes.append((0, counter))
    commit([gtsam.PriorFactorVector(A(0), np.zeros(2), meas2), gtsam.PriorFactorVector(Q(0), np.zeros(1), meas1)],
           [(0, 0)], [], {})
    counter += 1
    for step in range(1, 60):
        t = step * 100_000_000
        factors, new_nodes, removals, ivk = [], [], [], {}
        if step % 5 == 0 and len(nodes) >= 3:  # a node between the two before the newest
            (ta, ia), (tb, ib) = nodes[-3], nodes[-2]
            tm = (ta + tb) // 2
            off_e, n, old_slots = slots.pop((ia, ib))
            removals += old_slots
            removed.update(range(off_e, off_e + n))
            im = counter
            counter += 1
            nodes.insert(len(nodes) - 2, (tm, im))
            new_nodes.append((tm, im))
            ivk[(ia, im)] = (len(factors), 2)
            factors += between(ia, im, (tm - ta) / NS)
            ivk[(im, ib)] = (len(factors), 2)
            factors += between(im, ib, (tb - tm) / NS)
        tp, ip = nodes[-1]
        i = counter
        counter += 1
        nodes.append((t, i))
        new_nodes.append((t, i))
        ivk[(ip, i)] = (len(factors), 2)
        factors += between(ip, i, (t - tp) / NS)
        # measurements on a node up to four steps old (late arrivals)
        tk, ik = nodes[-1 - int(rng.integers(0, min(4, len(nodes) - 1) + 1))]
        factors.append(gtsam.PriorFactorVector(A(ik), rng.normal(size=2) * 3, meas2))
        factors.append(gtsam.PriorFactorVector(Q(ik), rng.normal(size=1) * 3, meas1))
        commit(factors, new_nodes, removals, ivk)
        window = set(sm.timestamps())
        nodes = [(tn, jn) for tn, jn in nodes if A(jn) in window]
        slots = {iv: s for iv, s in slots.items() if A(iv[0]) in window and A(iv[1]) in window}
    assert sm.marginalised > 50
    batch_graph = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    for k in range(everything.size()):
        if k not in removed:
            batch_graph.add(everything.at(k))
    for key in batch_graph.keyVector():
        init.insert(key, np.zeros(gtsam.symbolChr(key) == ord("a") and 2 or 1))
    lin = batch_graph.linearize(init)
    batch = lin.optimize()
    best = sm.getISAM2().calculateBestEstimate()  # full back-substitution (no wildfire threshold)
    for _, j in nodes:
        for key in (A(j), Q(j)):
            np.testing.assert_allclose(best.atVector(key), batch.at(key), atol=1e-8)
    marg = gtsam.Marginals(lin, batch)
    for _, j in nodes[:2] + nodes[-2:]:
        np.testing.assert_allclose(sm.marginalCovariance(A(j)), marg.marginalCovariance(A(j)), rtol=1e-7, atol=1e-12)


def test_leaving_node_covariance_equals_the_isam2_marginal(noiseless):
    """``SmootherGraph.pose_vel_covariance`` (the linearised window, every other variable
    eliminated) gives ISAM2's own ``marginalCovariance`` of the pose and velocity."""
    _, f, _ = noiseless
    g = f.graph
    nodes = [n for n in f.timeline.nodes if n.committed]
    assert len(nodes) > 5
    for n in (nodes[0], nodes[len(nodes) // 2], nodes[-1]):
        P, Pv = g.pose_vel_covariance(n)
        np.testing.assert_allclose(P, g.smoother.marginalCovariance(X(n.index)), rtol=1e-6,
                                   atol=1e-9 * np.abs(P).max())
        np.testing.assert_allclose(Pv, g.smoother.marginalCovariance(V(n.index)), rtol=1e-6,
                                   atol=1e-9 * np.abs(Pv).max())


def test_cached_preintegration_is_bitwise_the_one_from_scratch(noiseless):
    """``SmootherGraph.preintegrate`` continues a cached preintegration when the span grows
    from an IMU sample start (the same integration steps) and returns it again for the same
    span: the deltas equal a preintegration from scratch exactly."""
    _, f, _ = noiseless
    g, tl = f.graph, f.timeline
    t0 = tl.nodes[0].t_ns
    bias = gtsam.imuBias.ConstantBias(np.array([0.01, -0.02, 0.03]), np.array([1e-4, 2e-4, -1e-4]))
    g._pim_cache.clear()
    ends = [t0 + 40_000_000, t0 + 40_000_000, t0 + 85_000_000, t0 + 123_456_789, t0 + 150_000_000]
    for t1 in ends:
        cached = g.preintegrate(tl, t0, t1, bias)
        fresh = gtsam.PreintegratedCombinedMeasurements(g.params, bias)
        for fm, w, dt in tl.imu.segment(t0, t1):
            fresh.integrateMeasurement(fm, w, dt)
        assert cached.deltaTij() == fresh.deltaTij()
        assert np.array_equal(cached.deltaPij(), fresh.deltaPij())
        assert np.array_equal(cached.deltaVij(), fresh.deltaVij())
        assert np.array_equal(cached.deltaRij().matrix(), fresh.deltaRij().matrix())


def test_frozen_factor_from_the_gate_jacobians_equals_the_linearised_factor(monkeypatch):
    """``linearize_once`` without a second model evaluation: at every commit after convergence
    the ``LinearContainerFactor`` built from the Jacobians the gate computed
    (``SmootherGraph.frozen``) equals GTSAM's linearisation of the nonlinear factor at the
    estimate the commit sees (the stacked baro / ILS terms with their Z, L, E states, the GNSS
    position with its G state, the GNSS velocity): the gate and the commit see one estimate."""
    from collections import Counter

    from fusion.graph import SmootherGraph
    from fusion.predicted import predicted_group_factor

    seen: Counter = Counter()
    original = SmootherGraph.frozen

    def checked(self, terms, values):
        lin = original(self, terms, values)
        nonlinear = predicted_group_factor(terms) if terms[0].stackable else terms[0].factor()
        ref = self.linearized(nonlinear)
        assert list(lin.keys()) == list(ref.keys())
        A1, b1 = lin.linearize(values).jacobian()
        A2, b2 = ref.linearize(values).jacobian()
        np.testing.assert_allclose(A1, A2, rtol=1e-9, atol=1e-9 * np.abs(A2).max())
        np.testing.assert_allclose(b1, b2, rtol=1e-9, atol=1e-9 * max(np.abs(b2).max(), 1.0))
        seen["stacked" if terms[0].stackable else f"vector {len(lin.keys())} keys"] += 1
        return lin

    monkeypatch.setattr(SmootherGraph, "frozen", checked)
    res = simulate(_scenario(700.0), seed=4)
    f, outs = _run(res)
    # the stacked scalar terms, the GNSS position (x, v, b, g) and velocity (x, v, b)
    assert seen["stacked"] > 20 and seen["vector 4 keys"] > 5 and seen["vector 3 keys"] > 5, seen
    assert f.counts["gnss"]["fused"] > 10


def test_stacked_linearization_needs_every_term_linearised():
    from fusion.predicted import PredictedTerm, stacked_linearization

    off = ImuOffset(np.eye(3), np.zeros(3), 0.1, np.array([0, 0, 9.81]), np.zeros(3))
    keys = [gtsam.symbol(c, 1) for c in "xvbz"]
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.5)
    jac = (np.ones((1, 6)), np.ones((1, 3)), np.ones((1, 6)), np.ones((1, 1)))
    with_lin = PredictedTerm(*keys, off, None, np.zeros(1), noise, lin=(np.array([0.2]), jac))
    without = PredictedTerm(*keys, off, None, np.zeros(1), noise)
    k, J, e, n = stacked_linearization([with_lin, with_lin])
    assert k == keys and [a.shape for a in J] == [(2, 6), (2, 3), (2, 6), (2, 1)]
    np.testing.assert_array_equal(e, [0.2, 0.2])
    np.testing.assert_array_equal(n.sigmas(), [0.5, 0.5])
    with pytest.raises(ValueError, match="no linearisation"):
        stacked_linearization([with_lin, without])
    short = PredictedTerm(*keys, off, None, np.zeros(1), noise, lin=(np.array([0.2]), jac[:3]))
    with pytest.raises(ValueError, match="3 Jacobians for 4 keys"):
        stacked_linearization([short])


def test_the_latency_history_is_bounded_by_its_argument(noiseless):
    """``latency_history``: the filter's latency lists keep that many samples (a live session,
    which keeps its own statistics, passes a small one); bad values are refused."""
    res, f_default, _ = noiseless
    sc = res.scenario
    f = NavigationFilter(FusionOptions(), sc.runway, res.metadata,
                         {c.camera.name: c.camera for c in sc.cameras}, latency_history=7)
    for r in res.records[:4000]:
        f.push(r)
    for name in ("update_ms", "output_ms", "update_cpu_ms", "marginalise_cpu_ms"):
        values = getattr(f, name)
        assert values.maxlen == 7 and len(values) == 7, name
        assert len(getattr(f_default, name)) > 7, name  # the default keeps more
    for bad in (0, -1, 2.5, True, "10"):
        with pytest.raises(ValueError, match="latency_history"):
            NavigationFilter(FusionOptions(), sc.runway, res.metadata, latency_history=bad)
