"""The vision-error state on the demo chain (``python -m benchmarks.bench_fusion_vision_bias``).

``runwaynav demo``'s data: the built-in ``septfonds-gnss-loss`` simulated with rendered camera
frames (every 2nd frame within 900 m of the threshold) and the marker detector's fixes in place
of the simulated ones (``runwaynav.pipeline.simulate_with_detector``), simulated once and
replayed through :class:`fusion.filter.NavigationFilter`: the default options, then predicted
vision (``vision_attachment = predict``, which the state needs) with ``vision_bias`` off and on
for a few ``(vision_bias_fraction, vision_bias_tau_s)``. Printed per run: the NEES of
the smoothed grid nodes (all, and within 900 m where the fixes are), the fraction inside the
two-sided 95 % chi-square(6) bounds, and the 95th percentile of the altitude / lateral error of
the current state per distance bin. Not registered in ``python -m benchmarks`` (rendering and
detection take ~1 minute).
"""
from __future__ import annotations

import time

import numpy as np

from datasets.records import CameraFrame
from datasets.scenario import load_scenario
from fusion import evaluation
from fusion.filter import NavigationFilter
from fusion.options import Attachment, FusionOptions
from fusion.outputs import SmoothedState, StateEstimate

#: (vision attachment, vision_bias, fraction, tau_s) of the runs
SETTINGS = ((Attachment.SPLIT, False, 0.7, 10.0), (Attachment.PREDICT, False, 0.7, 10.0),
            (Attachment.PREDICT, True, 0.2, 60.0), (Attachment.PREDICT, True, 0.3, 10.0),
            (Attachment.PREDICT, True, 0.3, 60.0), (Attachment.PREDICT, True, 0.5, 30.0))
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


def main() -> None:
    from runwaynav.pipeline import simulate_with_detector

    sc = load_scenario("septfonds-gnss-loss")
    res, det = simulate_with_detector(sc, image_every=2, vision_range_m=VISION_RANGE_M)
    records = [r for r in res.records if not isinstance(r, CameraFrame)]
    truth = {t.t_ns: t for t in res.truth}
    print(f"benchmark fusion vision_bias: {sc.name}, detector fixes on every 2nd frame within "
          f"{VISION_RANGE_M:.0f} m ({det.detected} of {det.frames} frames detected)")
    print("  vision   bias  rho  tau s | NEES all (in 95 %) | NEES < 900 m (in 95 %) | p95 altitude / lateral, m, per bin "
          + " ".join(f"{lo:.0f}-{hi:.0f}" for lo, hi in evaluation.DISTANCE_BINS_M))
    for attach, on, rho, tau in SETTINGS:
        opts = FusionOptions(vision_attachment=attach, vision_bias=on, vision_bias_fraction=rho,
                             vision_bias_tau_s=tau)
        a, n, cells, cpu = _replay(sc, records, res.metadata, truth, opts)
        label = f"{attach.value:8s} " + (f"on  {rho:4.1f} {tau:5.0f}" if on else "off")
        print(f"  {label:26s}| {a['mean']:6.2f} ({a['inside_95_fraction']:.2f}, n={a['samples']}) | "
              f"{n['mean']:6.2f} ({n['inside_95_fraction']:.2f}, n={n['samples']}) | "
              + "; ".join(cells) + f"   [{cpu:.1f} s CPU]")


if __name__ == "__main__":
    main()
