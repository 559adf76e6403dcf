"""The vision-error state on the demo chain (``python -m benchmarks.bench_fusion_vision_bias
[--seeds N ...]``).

``runwaynav demo``'s data: the built-in ``septfonds-gnss-loss`` simulated with rendered camera
frames (every 2nd frame within 900 m of the threshold) and the marker detector's fixes in place
of the simulated ones (``runwaynav.pipeline.simulate_with_detector``), simulated once per seed
(the scenario's own seed, the demo's, unless ``--seeds`` is given: then the scenario's
seed, so the rendered ground texture and paint wear change as well as the flight) and replayed through
:class:`fusion.filter.NavigationFilter`: the defaults (the state on, split vision, the
coupling's measured per-component ``vision_bias_fraction``) against the state off (the
baseline: fixes fused as white noise, the default before 2026-12-15), one scalar fraction,
predicted vision, and the key-features coupling off and on. Printed per run: the NEES of the
smoothed grid nodes (all, and within 900 m where the fixes are), the fraction inside the
two-sided 95 % chi-square(6) bounds, and the 95th percentile of the altitude / lateral error of
the current state per distance bin; with several seeds, the mean NEES per setting. Not
registered in ``python -m benchmarks`` (rendering and detection take ~1 minute a seed).
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from datasets.records import CameraFrame
from datasets.scenario import load_scenario
from fusion import evaluation
from fusion.filter import NavigationFilter
from fusion.options import Attachment, FusionOptions, VisionCoupling
from fusion.outputs import SmoothedState, StateEstimate

#: (label, options) of the runs; ``vision_bias_fraction = None`` is the coupling's default
_P, _K = VisionCoupling.POSE, VisionCoupling.KEY_FEATURES
SETTINGS = (
    ("pose split  off (baseline)", FusionOptions(vision_bias=False)),
    ("pose split  default", FusionOptions()),
    ("pose split  rho 0.3 tau 10", FusionOptions(vision_bias_fraction=0.3, vision_bias_tau_s=10.0)),
    ("pose predict default", FusionOptions(vision_attachment=Attachment.PREDICT)),
    ("key  split  off", FusionOptions(vision_coupling=_K, vision_bias=False)),
    ("key  split  default", FusionOptions(vision_coupling=_K)),
)
VISION_RANGE_M = 900.0


def _replay(sc, records, metadata, truth, options: FusionOptions) -> tuple[dict, dict, list[str], float]:
    f = NavigationFilter(options, sc.runway, metadata, {c.camera.name: c.camera for c in sc.cameras})
    states, smoothed = [], []
    c0 = time.process_time()
    for r in records:
        for o in f.push(r):
            if isinstance(o, StateEstimate):
                states.append(o)
            elif isinstance(o, SmoothedState):
                smoothed.append(o)
    smoothed += [o for o in f.finish() if isinstance(o, SmoothedState)]
    cpu = time.process_time() - c0
    R = sc.runway.frame.R_NtoR
    near = [s for s in smoothed if s.t_ns in truth and -(R @ truth[s.t_ns].p_BinN_m)[2] < VISION_RANGE_M]
    dist, err = evaluation.errors(states, truth, R)
    cells = []
    for lo, hi in evaluation.DISTANCE_BINS_M:
        sel = (dist >= lo) & (dist < hi)
        if sel.any():
            a, l = np.percentile(np.abs(err[sel, :2]), 95, axis=0)
            cells.append(f"{a:.3f} / {l:.3f}")
        else:
            cells.append("-")
    return (evaluation.nees_summary(evaluation.pose_nees(smoothed, truth)),
            evaluation.nees_summary(evaluation.pose_nees(near, truth)), cells, cpu)


def main(argv: list[str] | None = None) -> None:
    import argparse

    from runwaynav.pipeline import simulate_with_detector

    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_fusion_vision_bias")
    ap.add_argument("--seeds", type=int, nargs="+", default=None,
                    help="simulation seeds (default: the scenario's own, the demo's)")
    args = ap.parse_args(argv)
    sc = load_scenario("septfonds-gnss-loss")
    means: dict[str, list[tuple[float, float]]] = {label: [] for label, _ in SETTINGS}
    for seed in args.seeds or [None]:
        # a seed of the whole scenario: the renderer's ground texture and paint wear change too
        run = sc if seed is None else replace(sc, seed=seed)
        res, det = simulate_with_detector(run, image_every=2, vision_range_m=VISION_RANGE_M)
        records = [r for r in res.records if not isinstance(r, CameraFrame)]
        truth = {t.t_ns: t for t in res.truth}
        print(f"benchmark fusion vision_bias: {sc.name}, seed {sc.seed if seed is None else seed}, "
              f"detector fixes on every 2nd frame within {VISION_RANGE_M:.0f} m ({det.detected} of "
              f"{det.frames} frames detected)")
        print("  vision, state              | NEES all (in 95 %) | NEES < 900 m (in 95 %) | p95 altitude / "
              "lateral, m, per bin " + " ".join(f"{lo:.0f}-{hi:.0f}" for lo, hi in evaluation.DISTANCE_BINS_M))
        for label, opts in SETTINGS:
            a, n, cells, cpu = _replay(sc, records, res.metadata, truth, opts)
            means[label].append((a["mean"], n["mean"]))
            print(f"  {label:27s}| {a['mean']:6.2f} ({a['inside_95_fraction']:.2f}, n={a['samples']}) | "
                  f"{n['mean']:6.2f} ({n['inside_95_fraction']:.2f}, n={n['samples']}) | "
                  + "; ".join(cells) + f"   [{cpu:.1f} s CPU]")
    if len(args.seeds or []) > 1:
        base = np.mean(means[SETTINGS[0][0]], axis=0)
        print(f"mean NEES over {len(args.seeds)} seeds (all / < 900 m), and ratio to the baseline:")
        for label, _ in SETTINGS:
            m = np.mean(means[label], axis=0)
            print(f"  {label:27s}| {m[0]:6.2f} / {m[1]:6.2f}   ({m[0] / base[0]:.2f} / {m[1] / base[1]:.2f})")


if __name__ == "__main__":
    main()
