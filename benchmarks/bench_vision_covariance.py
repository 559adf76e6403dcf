"""Calibration of the detector's pose covariance (``python -m benchmarks.bench_vision_covariance``).

The reported ``Detection.cov_pose`` is the planar-PnP covariance of the refined corners with the
corrections of ``vision.pose.consistent_pose_covariance``, the corners' covariances being those
of the model of ``vision.detector._model_corner_cov`` (the line fits with an isotropic floor and
the narrow-bar floor); the five parameters are ``DetectorOptions``' ``cov_residual_scale``,
``cov_height_bias_px``, ``cov_correlation_floor``, ``cov_narrow_bar_px`` and
``cov_corner_floor_px`` (docs/vision.md, "Pose covariance"). This script measures how
consistent they are and re-derives them:

1. ``collect``: the built-in ``septfonds-narrow`` and ``septfonds-wide`` approaches are flown by
   the simulator for several seeds, exactly as ``runwaynav evaluate-vision --seed N`` does (the
   renderer seeded with ``16 N``, the scenario's render options, the sensor's JPEG round trip);
   every ``every``-th exposure within ``max_distance_m`` of the threshold is detected once, with
   the model's floors set to the refinement's own (``cov_narrow_bar_px = 0``,
   ``cov_corner_floor_px = RefineOptions.corner_sigma_floor_px``) so that
   ``Detection.cov_corners_px2`` are the refinement's corner covariances themselves (the model
   is not a PnP weight: the pose is the same). ``collect_static`` adds per camera and seed the
   30 static frames of ``tests/test_vision_consistency.py``'s generator (other seeds than the
   test's).
2. ``reported_cov_pose`` recomputes the detector's ``cov_pose`` of a detection for any values of
   the five parameters (``tests/test_vision_consistency.py`` checks it against ``detect``), so a
   grid over them costs no rendering.
3. per camera x seed x distance bin the NEES ``e^T P^-1 e`` of the pose error in the Pose3
   tangent (``vision.evaluation.pose_nees``; 6 if consistent) is summarised by its mean and
   median; the grid's score is the mean over those cells (with at least ``MIN_CELL``
   detections, up to 800 m) of ``log(mean NEES / 6)^2``, so every cell counts alike and a NEES
   twice too large costs as much as one half too small.

Printed: the score, the cell table and the pooled mean / median per scenario and seed under the
defaults before this calibration (``BASELINE``, the same samples: the ratio is against it),
under the current defaults and at the grid's best point; the edge bias of the refined corners
(:func:`edge_bias_table`); and per parameter the best score with the others free (how well the
data pins it). Not registered in ``python -m benchmarks`` (rendering and detection take ~15
minutes at a load of 5-7 on two shared cores). ``--cache FILE`` keeps the detections (pickle)
for re-runs of the grid; ``--seeds``, ``--scenarios``, ``--static``, ``--every``,
``--max-distance-m`` change the sample, ``--render FIELD=VALUE`` and ``--uniform-wear`` the
rendering (diagnostics of the edge bias, with ``--no-grid``).
"""
from __future__ import annotations

import argparse
import itertools
import math
import pickle
import sys
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from vision.detector import DetectorOptions, _model_corner_cov
from vision.evaluation import pose_tangent_error
from vision.pose import consistent_pose_covariance, pose_point_jacobian, project_inR
from vision.refine import RefineOptions

SCENARIOS = ("septfonds-narrow", "septfonds-wide")
SEEDS = (1, 2, 3, 4)
#: distance bins of the cell table, m (evaluate-vision's bins and 600-800 m)
BINS_M = ((50.0, 100.0), (100.0, 200.0), (200.0, 300.0), (300.0, 400.0), (400.0, 500.0),
          (500.0, 600.0), (600.0, 800.0))
#: fewest detections for a cell to enter the score
MIN_CELL = 5
#: the grid (the ``DetectorOptions`` covariance parameters)
GRID = {
    "cov_residual_scale": (0.3, 0.4, 0.5, 0.6, 0.7, 0.8),
    "cov_height_bias_px": (0.0, 0.01, 0.02, 0.04),
    "cov_correlation_floor": (0.003, 0.01, 0.03),
    "cov_narrow_bar_px": (0.15, 0.3, 0.45, 0.6),
    "cov_corner_floor_px": (0.005, 0.01, 0.015, 0.02, 0.03, 0.04),
}
PARAMS = tuple(GRID)
#: the defaults before this calibration (sized for the renderer's old edge bias): the baseline
BASELINE = {"cov_residual_scale": 0.5, "cov_height_bias_px": 0.04, "cov_correlation_floor": 0.01,
            "cov_narrow_bar_px": 0.45, "cov_corner_floor_px": 0.04}


@dataclass(frozen=True)
class Sample:
    """One detection with what its reported covariance is computed from.

    Attributes:
        scenario, seed: the approach; distance_m: the truth's distance to the threshold, m.
        K: (3, 3) camera matrix (undistorted px).
        R_CtoR, p_CinR_m: the detector's pose; R_true, p_true_m: the renderer's truth.
        P_inR_m: (n, 3) corners of the refined bars in R (NL, NR, FR, FL per bar).
        uv_px: (n, 2) their refined image positions; cov_line_px2: (n, 2, 2) the refinement's
            covariances of them (``Refined.cov_px2``: the line fits plus
            ``RefineOptions.corner_sigma_floor_px^2 I``, default refinement options).
        corners_px: (m, 4, 2) the refined bars' corners (m = n / 4), for the floor.
        corner_error_px: (m, 4, 2) those corners minus the renderer's truth (None if not
            recorded).
    """

    scenario: str
    seed: int
    distance_m: float
    K: np.ndarray
    R_CtoR: np.ndarray
    p_CinR_m: np.ndarray
    R_true: np.ndarray
    p_true_m: np.ndarray
    P_inR_m: np.ndarray
    uv_px: np.ndarray
    cov_line_px2: np.ndarray
    corners_px: np.ndarray
    corner_error_px: np.ndarray | None = None


def sample_from_detection(scenario: str, seed: int, distance_m: float, K: np.ndarray,
                          corners_inR_m: np.ndarray, det, R_true: np.ndarray,
                          p_true_m: np.ndarray, options: DetectorOptions | None = None,
                          truth_corners_px: np.ndarray | None = None) -> Sample:
    """A :class:`Sample` of a detected ``vision.Detection`` made with ``options`` (default:
    ``collect``'s, whose model adds nothing to the refinement's covariances; otherwise the
    model's floors are taken off ``cov_corners_px2``); ``truth_corners_px`` (B, 4, 2) gives the
    corner errors."""
    if not det.detected:
        raise ValueError(f"not a detection: {det.reason}")
    ok = np.all(np.isfinite(det.corners_px.reshape(len(det.corners_px), -1)), axis=1)
    corners = det.corners_px[ok]
    cov_line = det.cov_corners_px2[ok]
    if options is not None:
        cov_line = cov_line - (_model_corner_cov(np.zeros_like(cov_line), corners, options)
                               - _model_corner_cov(np.zeros_like(cov_line), corners,
                                                   collection_options(options.refine)))
    return Sample(scenario, int(seed), float(distance_m), np.asarray(K, float),
                  np.asarray(det.R_CtoR, float), np.asarray(det.p_CinR_m, float),
                  np.asarray(R_true, float), np.asarray(p_true_m, float),
                  np.asarray(corners_inR_m, float)[ok].reshape(-1, 3), corners.reshape(-1, 2),
                  cov_line.reshape(-1, 2, 2), corners,
                  None if truth_corners_px is None else corners - truth_corners_px[ok])


def collection_options(refine: RefineOptions | None = None) -> DetectorOptions:
    """Detector options whose reported corner covariances are the refinement's own."""
    refine = RefineOptions() if refine is None else refine
    return DetectorOptions(refine=refine, cov_narrow_bar_px=0.0,
                           cov_corner_floor_px=refine.corner_sigma_floor_px)


def reported_cov_pose(s: Sample, options: DetectorOptions) -> np.ndarray:
    """The ``cov_pose`` that ``MarkerDetector.detect`` reports for this detection under
    ``options``' covariance parameters (the pose itself does not depend on them; the
    refinement options must be those the sample was made with)."""
    cov_c = _model_corner_cov(s.cov_line_px2.reshape(-1, 4, 2, 2), s.corners_px,
                              options).reshape(-1, 2, 2)
    return consistent_pose_covariance(s.K, s.R_CtoR, s.p_CinR_m, s.P_inR_m, s.uv_px, cov_c,
                                      options.cov_residual_scale, options.cov_height_bias_px,
                                      options.cov_correlation_floor)


def nees(s: Sample, cov_pose: np.ndarray) -> float:
    """``e^T P^-1 e`` of the sample's pose error (Pose3 tangent) under ``cov_pose``."""
    e = pose_tangent_error(s.R_CtoR, s.p_CinR_m, s.R_true, s.p_true_m)
    return float(e @ np.linalg.solve(cov_pose, e))


def collect(scenario_name: str, seed: int, every: int = 2, max_distance_m: float = 800.0,
            render_overrides: dict | None = None, uniform_wear: bool = False,
            log=print) -> list[Sample]:
    """Detections on one rendered approach (as ``vision.evaluation.evaluate`` renders it).

    ``render_overrides`` replace fields of the scenario's render options (e.g. ``paint_wear``);
    ``uniform_wear`` replaces the renderer's paint-wear field by its mean (the same loss of
    paint contrast without its texture; a diagnostic that reaches into the renderer)."""
    import cv2

    from datasets.frames import R_from_quat_wxyz
    from datasets.render import Renderer, RenderOptions
    from datasets.scenario import load_scenario
    from datasets.simulator import simulate
    from vision.detector import MarkerDetector
    from vision.evaluation import rendering_hook

    sc = load_scenario(scenario_name)
    camera = sc.cameras[0].camera
    runway = sc.runway
    options = sc.render[0] if getattr(sc, "render", ()) else RenderOptions()
    if render_overrides:
        options = replace(options, **render_overrides)
    renderer = Renderer(camera, runway, options, seed=seed * 16)
    if uniform_wear:
        tex = renderer._textures
        renderer._textures = replace(tex, wear=[np.full_like(w, w.mean()) for w in tex.wear])
    detector = MarkerDetector(camera, runway.marker, collection_options())
    P_all = runway.marker.corners_inR_m()
    K = camera.intrinsics.K
    out: list[Sample] = []
    counts = [0, 0]
    t0 = time.process_time()

    def on_frame(frame) -> None:
        tr = frame.truth
        if not np.all(tr.corners_visible):
            return
        counts[0] += 1
        image = cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_UNCHANGED)
        det = detector.detect(image)
        if det.detected:
            counts[1] += 1
            out.append(sample_from_detection(scenario_name, seed, tr.distance_to_threshold_m, K,
                                             P_all, det, R_from_quat_wxyz(tr.q_CtoR_wxyz),
                                             tr.p_CinR_m, truth_corners_px=tr.corners_px))

    simulate(sc, seed=seed,
             image_hook=rendering_hook(renderer, camera.name, runway, every, max_distance_m, on_frame))
    log(f"  {scenario_name} seed {seed}: {counts[1]} detections of {counts[0]} frames "
        f"(every {every}th <= {max_distance_m:.0f} m), {time.process_time() - t0:.0f} s CPU")
    return out


#: the static sets: cameras, and frames per set
STATIC_CAMERAS = ("sztaki-narrow", "sztaki-wide")
STATIC_FRAMES = 30


def collect_static(camera_name: str, seed: int, renderer_seed: int | None = None,
                   n_frames: int = STATIC_FRAMES, log=print) -> list[Sample]:
    """Detections on static frames as ``tests/test_vision_consistency.py`` renders them (80-600
    m, random height, lateral offset and attitude from ``numpy.random.default_rng(seed)``, the
    renderer's default options with a JPEG round trip, no motion; the renderer seeded with
    ``renderer_seed``, default ``16 seed + 5``). The scenario name of the samples is
    ``static-<camera>``."""
    import cv2

    from datasets.camera import load_camera
    from datasets.frames import R_from_quat_wxyz
    from datasets.render.renderer import Renderer, scattered_approach_poses
    from datasets.runway import load_runway
    from vision.detector import MarkerDetector

    cam = load_camera(camera_name)
    runway = load_runway("septfonds")
    renderer = Renderer(cam, runway, seed=16 * seed + 5 if renderer_seed is None
                        else renderer_seed)
    detector = MarkerDetector(cam, runway.marker, collection_options())
    out: list[Sample] = []
    t0 = time.process_time()
    for k, (R, p) in enumerate(scattered_approach_poses(n_frames, seed)):
        frame = renderer.render(R, p, frame_id=k)
        image = cv2.imdecode(np.frombuffer(frame.encode(), np.uint8), cv2.IMREAD_UNCHANGED)
        det = detector.detect(image)
        tr = frame.truth
        if det.detected:
            out.append(sample_from_detection(f"static-{camera_name}", seed,
                                             tr.distance_to_threshold_m, cam.intrinsics.K,
                                             runway.marker.corners_inR_m(), det,
                                             R_from_quat_wxyz(tr.q_CtoR_wxyz), tr.p_CinR_m,
                                             truth_corners_px=tr.corners_px))
    log(f"  static {camera_name} seed {seed}: {len(out)} detections of {n_frames} frames, "
        f"{time.process_time() - t0:.0f} s CPU")
    return out


@dataclass
class _Parts:
    """Per sample and corner model (narrow-bar and isotropic floors): ``P0``, ``chi2 / dof`` and
    the bias gain for 1 px, so a grid over the other three parameters is a few 6 x 6
    operations."""

    P0: np.ndarray
    chi2_dof: float
    g1: np.ndarray
    e: np.ndarray


def _parts(s: Sample, options: DetectorOptions) -> _Parts:
    cov_c = _model_corner_cov(s.cov_line_px2.reshape(-1, 4, 2, 2), s.corners_px,
                              options).reshape(-1, 2, 2)
    W = np.linalg.inv(cov_c)
    J = pose_point_jacobian(s.K, s.R_CtoR, s.p_CinR_m, s.P_inR_m)
    P0 = np.linalg.inv(np.einsum("nai,nab,nbj->ij", J, W, J))
    P0 = 0.5 * (P0 + P0.T)
    n = len(s.P_inR_m)
    r = s.uv_px - project_inR(s.K, s.R_CtoR, s.p_CinR_m, s.P_inR_m)
    chi2 = float(np.einsum("na,nab,nb->", r, W, r))
    b = np.zeros((n, 2))
    near = (np.arange(n) % 4) < 2
    b[near, 1], b[~near, 1] = 0.5, -0.5
    g1 = P0 @ np.einsum("nai,nab,nb->i", J, W, b)
    e = pose_tangent_error(s.R_CtoR, s.p_CinR_m, s.R_true, s.p_true_m)
    return _Parts(P0, chi2 / max(2 * n - 6, 1), g1, e)


def _cov_from_parts(p: _Parts, scale: float, bias_px: float, corr: float) -> np.ndarray:
    s = float(np.clip(scale * p.chi2_dof, 1.0, 25.0))
    cov = s * p.P0
    if bias_px > 0:
        g = bias_px * p.g1
        cov = cov + np.outer(g, g)
    if corr > 0:
        cov = cov + corr * np.diag(np.diag(cov))
    return 0.5 * (cov + cov.T)


def _key(s: Sample) -> tuple[str, int, int] | None:
    for i, (lo, hi) in enumerate(BINS_M):
        if lo <= s.distance_m < hi:
            return s.scenario, s.seed, i
    return None


def cell_table(samples: list[Sample], values: np.ndarray) -> dict[tuple, tuple[int, float, float]]:
    """(scenario, seed, bin index) -> (detections, NEES mean, NEES median)."""
    cells: dict[tuple, list[float]] = {}
    for s, v in zip(samples, values):
        k = _key(s)
        if k is not None:
            cells.setdefault(k, []).append(float(v))
    return {k: (len(v), float(np.mean(v)), float(np.median(v))) for k, v in sorted(cells.items())}


def score(cells: dict[tuple, tuple[int, float, float]]) -> tuple[float, float]:
    """(mean over the cells with >= MIN_CELL detections of log(mean / 6)^2, worst such cell's
    |log(mean / 6)|)."""
    d = [math.log(m / 6.0) for n, m, _ in cells.values() if n >= MIN_CELL]
    if not d:  # a sample too small for any cell
        return float("nan"), float("nan")
    return float(np.mean(np.square(d))), float(np.max(np.abs(d)))


def _format(cells: dict[tuple, tuple[int, float, float]]) -> str:
    head = "| scenario | seed | " + " | ".join(f"{lo:.0f}-{hi:.0f}" for lo, hi in BINS_M) + " m |"
    lines = [head, "|" + "---|" * (len(BINS_M) + 2)]
    for sc, seed in sorted({(k[0], k[1]) for k in cells}):
        row = []
        for i in range(len(BINS_M)):
            c = cells.get((sc, seed, i))
            row.append("–" if c is None else f"{c[1]:.2f} ({c[2]:.1f}) n={c[0]}")
        lines.append(f"| {sc} | {seed} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def _mean_median(v: list[float]) -> str:
    return f"{np.mean(v):.2f} ({np.median(v):.1f})" if v else "-"


def _pooled(samples: list[Sample], values: np.ndarray) -> str:
    """Per scenario: mean / median of every detection and the share above chi2_6's 99.9 %;
    per scenario x seed: mean (median) within 700 m (the band test's range) and in all."""
    out = []
    for sc in sorted({s.scenario for s in samples}):
        v = np.array([x for s, x in zip(samples, values) if s.scenario == sc])
        seeds = []
        for seed in sorted({s.seed for s in samples if s.scenario == sc}):
            a = [x for s, x in zip(samples, values) if s.scenario == sc
                 and s.seed == seed and s.distance_m < 700.0]
            b = [x for s, x in zip(samples, values) if s.scenario == sc and s.seed == seed]
            seeds.append(f"{seed}: {_mean_median(a)} / {_mean_median(b)}")
        out.append(f"  {sc}: mean {v.mean():.2f}, median {np.median(v):.2f}, > 22.5 (chi2_6 "
                   f"99.9 %) {np.mean(v > 22.5) * 100:.1f} % of {len(v)}; per seed, < 700 m / "
                   f"all: " + ", ".join(seeds))
    return "\n".join(out)


def edge_bias_table(samples: list[Sample]) -> str:
    """Per scenario x seed x bin (to 600 m): the altitude error bias / std (m, as
    ``evaluate-vision``) and the mean v error of the refined near and far corners against the
    truth and the bar height error (near - far, + = bars measured taller), px."""
    cells: dict[tuple, list[Sample]] = {}
    for s in samples:
        k = _key(s)
        if k is not None and k[2] < 6 and s.corner_error_px is not None:
            cells.setdefault(k, []).append(s)
    lines = ["| scenario | seed | bin [m] | n | altitude bias / std [m] | near v [px] | far v [px] "
             "| bar height [px] |", "|---|---|---|---|---|---|---|---|"]
    for (sc, seed, i), ss in sorted(cells.items()):
        alt = np.array([-(s.p_CinR_m[1] - s.p_true_m[1]) for s in ss])
        near = np.mean([s.corner_error_px[:, :2, 1].mean() for s in ss])
        far = np.mean([s.corner_error_px[:, 2:, 1].mean() for s in ss])
        std = alt.std(ddof=1) if len(alt) > 1 else float("nan")
        flag = "**" if abs(alt.mean()) > std else ""
        lo, hi = BINS_M[i]
        lines.append(f"| {sc} | {seed} | {lo:.0f}-{hi:.0f} | {len(ss)} | {flag}{alt.mean():+.4f} / "
                     f"{std:.4f}{flag} | {near:+.3f} | {far:+.3f} | {near - far:+.3f} |")
    return "\n".join(lines)


def grid_search(samples: list[Sample]) -> tuple[dict[str, float], dict[tuple, float]]:
    """The grid point of least :func:`score` and the score of every grid point."""
    scores: dict[tuple, float] = {}
    for narrow, floor in itertools.product(GRID["cov_narrow_bar_px"],
                                           GRID["cov_corner_floor_px"]):
        model = DetectorOptions(cov_narrow_bar_px=narrow, cov_corner_floor_px=floor)
        parts = [_parts(s, model) for s in samples]
        for scale, bias, corr in itertools.product(GRID["cov_residual_scale"],
                                                   GRID["cov_height_bias_px"],
                                                   GRID["cov_correlation_floor"]):
            v = np.array([p.e @ np.linalg.solve(_cov_from_parts(p, scale, bias, corr), p.e)
                          for p in parts])
            scores[(scale, bias, corr, narrow, floor)] = score(cell_table(samples, v))[0]
    best = min(scores, key=scores.get)
    return dict(zip(PARAMS, best)), scores


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_vision_covariance",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--static", type=int, default=1, choices=(0, 1),
                    help="also the static sets of STATIC_CAMERAS for every seed (default 1)")
    ap.add_argument("--render", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a render option (a number), e.g. paint_wear=0")
    ap.add_argument("--uniform-wear", action="store_true",
                    help="the paint-wear field replaced by its mean (diagnostic)")
    ap.add_argument("--no-grid", action="store_true",
                    help="only the current defaults' tables and the edge bias")
    ap.add_argument("--every", type=int, default=2)
    ap.add_argument("--max-distance-m", type=float, default=800.0)
    ap.add_argument("--cache", type=Path, default=None,
                    help="pickle of the detections: read if it exists, else written")
    args = ap.parse_args(argv)
    if args.every < 1 or not args.max_distance_m > 0 or min(args.seeds) < 0:
        ap.error("--every >= 1, --max-distance-m > 0 and seeds >= 0")
    overrides = {}
    for item in args.render:
        key, sep, value = item.partition("=")
        try:
            overrides[key.strip()] = float(value)
        except ValueError:
            ap.error(f"--render {item!r}: expected FIELD=NUMBER")
        if not sep:
            ap.error(f"--render {item!r}: expected FIELD=NUMBER")
    if overrides:
        from datasets.render import RenderOptions

        names = {f.name for f in fields(RenderOptions)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            ap.error(f"--render: unknown render option(s) {', '.join(unknown)}")
        try:
            replace(RenderOptions(), **overrides)
        except (TypeError, ValueError) as exc:
            ap.error(f"--render: {exc}")
    with open("/proc/loadavg") as f:
        print(f"load average at start: {f.read().split()[:3]}")
    if args.cache is not None and not args.cache.parent.is_dir():
        ap.error(f"--cache {args.cache}: no such directory")
    if args.cache is not None and args.cache.exists():
        try:
            with open(args.cache, "rb") as f:
                samples = [Sample(**d) for d in pickle.load(f)]
        except (OSError, pickle.UnpicklingError, EOFError, TypeError) as exc:
            ap.error(f"--cache {args.cache}: not a detections file of this script ({exc})")
        print(f"{len(samples)} detections from {args.cache}")
    else:
        samples = []
        for sc in args.scenarios:
            for seed in args.seeds:
                samples.extend(collect(sc, seed, args.every, args.max_distance_m, overrides,
                                       args.uniform_wear))
        if args.static:
            for cam in STATIC_CAMERAS:
                for seed in args.seeds:
                    samples.extend(collect_static(cam, seed))
        if args.cache is not None:
            with open(args.cache, "wb") as f:  # plain dicts: readable from any __main__
                pickle.dump([vars(s) for s in samples], f)
    keep = set(args.scenarios) | ({f"static-{c}" for c in STATIC_CAMERAS} if args.static
                                  else set())
    samples = [s for s in samples if s.seed in args.seeds and s.scenario in keep]
    if not samples:
        print("no detections in the sample")
        return 1
    if overrides or args.uniform_wear:
        print(f"render overrides {overrides}, uniform wear {args.uniform_wear}")

    def evaluated(options):
        v = np.array([nees(s, reported_cov_pose(s, options)) for s in samples])
        cells = cell_table(samples, v)
        return v, cells, *score(cells)

    v_base, cells, sc_base, worst_base = evaluated(replace(DetectorOptions(), **BASELINE))
    print(f"\nbaseline (the defaults before) {BASELINE}: score {sc_base:.4f}, worst cell "
          f"|log(mean/6)| {worst_base:.2f}\nNEES mean (median) per cell:\n{_format(cells)}\n"
          f"pooled:\n{_pooled(samples, v_base)}")
    default = DetectorOptions()
    cur = {k: getattr(default, k) for k in PARAMS}
    v_cur, cells, sc_cur, worst_cur = evaluated(default)
    print(f"\ncurrent defaults {cur}: score {sc_cur:.4f} (baseline {sc_base:.4f}, ratio "
          f"{sc_cur / sc_base:.2f}), worst cell |log(mean/6)| {worst_cur:.2f}\n"
          f"NEES mean (median) per cell:\n{_format(cells)}\npooled:\n{_pooled(samples, v_cur)}")
    if any(s.corner_error_px is not None for s in samples):
        print(f"\nedge bias of the refined corners:\n{edge_bias_table(samples)}")
    if args.no_grid:
        return 0
    if math.isnan(sc_cur):
        print(f"\nno cell has {MIN_CELL} detections: too small a sample for the grid")
        return 1

    t0 = time.process_time()
    best, scores = grid_search(samples)
    opt = replace(default, **best)
    v_best = np.array([nees(s, reported_cov_pose(s, opt)) for s in samples])
    # the decomposed grid evaluation agrees with the detector's own formula
    p = _parts(samples[0], opt)
    c_parts = _cov_from_parts(p, opt.cov_residual_scale, opt.cov_height_bias_px,
                              opt.cov_correlation_floor)
    assert np.allclose(c_parts, reported_cov_pose(samples[0], opt), rtol=1e-9, atol=0.0)
    cells = cell_table(samples, v_best)
    sc_best, worst_best = score(cells)
    print(f"\nbest grid point {best} ({len(scores)} points, {time.process_time() - t0:.0f} s "
          f"CPU): score {sc_best:.4f} (current {sc_cur:.4f}, ratio {sc_best / sc_cur:.2f}), "
          f"worst cell |log(mean/6)| {worst_best:.2f}\nNEES mean (median) per cell:\n"
          f"{_format(cells)}\npooled:\n{_pooled(samples, v_best)}")
    print("\nhow well each parameter is pinned (best score with the others free):")
    for i, name in enumerate(PARAMS):
        row = [f"{x}: {min(v for k, v in scores.items() if k[i] == x):.4f}" for x in GRID[name]]
        print(f"  {name}: " + ", ".join(row))
    with open("/proc/loadavg") as f:
        print(f"load average at end: {f.read().split()[:3]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
