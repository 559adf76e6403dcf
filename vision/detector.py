"""The threshold-marker detector of seed 000 (section 3): all stages, and its output record.

``MarkerDetector(camera, marker, options).detect(image) -> Detection`` runs

0. :func:`vision.image.to_gray_u8` (validation, grayscale),
1. :func:`vision.edges.row_scan` (Sobel on every 2nd row) and
   :func:`vision.edges.column_scan` (the same on the transposed image, where a clamp can be
   closed: :func:`vision.quads.clamp_region` of the left / right segment pairs),
2. :func:`vision.chains.chain_segments_many` (edge chains pruned to segments),
3. :func:`vision.quads.find_quads` (clamps to LRBT / LRT / LRB quadrangles),
4. :func:`vision.matching.match_marker` (representation matching, rejection threshold),
5. :func:`vision.refine.refine_corners` (top view with undistortion, refined corners), which also
   verifies the match: a match whose bars the top view does not confirm (at least half of the
   marker) is dropped and the next-best one tried; a partly refined marker is checked against
   every other reading of the same bars (the pattern moved by whole bars) by the contrast at
   every pattern position, and rejected when two readings are supported alike,
6. :mod:`vision.pose` (homography decomposition refined by planar PnP, key features and their
   covariances propagated from the corner covariances), and
   :func:`vision.sidelines.detect_side_lines` (the runway edges around the marker),

and a final consistency gate (reprojection rms, camera above the runway and before the bars).
Every failure is a ``Detection(detected=False, reason=...)``; ``detect`` does not raise for a bad
image. :func:`detection_to_vision_fix` turns a detection into the ``datasets.records.VisionFix``
the fusion consumes.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from datasets.camera import Camera
from datasets.frames import quat_wxyz_from_R
from datasets.records import VisionFix
from datasets.runway import Marker
from vision.chains import ChainOptions, chain_segments_many
from vision.edges import EdgeKind, EdgeOptions, column_scan, row_scan
from vision.image import ImageError, to_gray_u8
from vision.kernels import warm_up as warm_up_kernels
from vision.matching import MatchOptions, match_marker
from vision.pose import (PoseError, PoseFit, consistent_pose_covariance, homography_from_points,
                         ippe_poses, key_features,
                         key_features_jacobian, pose_from_homography, refine_pose)
from vision.quads import QuadOptions, Quads, clamp_region, find_quads, side_pairs
from vision.refine import (RefineOptions, Refined, reading_order, refine_corners,
                           shifted_contrasts)
from vision.sidelines import Polarity, SideLineOptions, SideLines, detect_side_lines

__all__ = ["DetectorOptions", "Detection", "MarkerDetector", "detection_to_vision_fix"]


@dataclass(frozen=True)
class DetectorOptions:
    """Options of every stage, plus the final gate.

    Attributes:
        edges, chains, quads, match, refine, side_lines: the stage options (their defaults are
            documented on each class).
        max_rms_px: largest rms reprojection error of the refined corners, px (default 1.5).
        min_altitude_m: the camera must be at least this high above the runway plane (default
            0.5 m); a pose below it is a mirror solution or a false match.
        match_attempts: matches tried when the top view refutes the best one (default 3).
        clamp_region: scan the transposed image only where a horizontal segment can clamp a
            left / right segment pair (default True; False scans the whole image, same
            candidates up to chains cut at the region's border, several times slower on
            textured ground).
        cov_residual_scale, cov_height_bias_px, cov_correlation_floor: the corrections of the
            reported ``cov_pose`` (defaults 0.6, 0.01 px, 0.01; see
            :func:`vision.pose.consistent_pose_covariance` and docs/vision.md): the residual
            variance factor, the bar-height bias (0.04 px before the renderer's edges were
            exact; 0 turns it off), the correlation bound. The key-feature covariance follows
            from the corrected ``cov_pose``.
        cov_narrow_bar_px: model floor across the side edges of narrow bars, added to the
            reported corner covariances (and so to ``cov_pose``) but not to the PnP weights:
            ``(cov_narrow_bar_px / w)^2`` along the bar's near edge of ``w`` px (default 0.6:
            0.24 px for a 2.5 px wide bar, 0.013 px for a 45 px one). The side edges of bars
            2-3 px wide are noisier than their line fits say (yaw / lateral errors ~2x the
            reported sigma on the wide camera beyond 600 m; docs/vision.md).
        cov_corner_floor_px: isotropic model floor of every reported corner covariance, px, in
            place of the refinement's ``RefineOptions.corner_sigma_floor_px`` (which stays the
            floor of the PnP weights, so the estimate is unchanged; default 0.01: with the
            renderer's exact edges the refinement's 0.04 px made ``cov_pose`` ~1.5x too large
            within 200 m). The five defaults are calibrated over seeds and both cameras by
            ``benchmarks/bench_vision_covariance.py`` (docs/vision.md, "Pose covariance").
        resolve_readings: check the chosen reading of a partly refined marker against every
            other reading of the same refined bars (the pattern moved by whole bars, e.g.
            septfonds bars 0, 1, 3, 4 read as 1, 2, 4, 5) by the contrast at every pattern
            position (default True; False keeps the reading of the verification, which was
            wrong in 16 of 130 wide-camera detections at 800-1000 m, docs/vision.md).
        reading_contrast: a pattern position shows a bar under a reading when the top view
            there is this many grey levels brighter than every strip around it (default 10,
            half the refinement's ``min_contrast``: a bar too small or worn to be refined is
            still brighter than the ground). The reading showing the most bars wins; a tie
            with another reading is rejected as ambiguous.
    """

    edges: EdgeOptions = field(default_factory=EdgeOptions)
    chains: ChainOptions = field(default_factory=ChainOptions)
    quads: QuadOptions = field(default_factory=QuadOptions)
    match: MatchOptions = field(default_factory=MatchOptions)
    refine: RefineOptions = field(default_factory=RefineOptions)
    side_lines: SideLineOptions = field(default_factory=SideLineOptions)
    max_rms_px: float = 1.5
    min_altitude_m: float = 0.5
    match_attempts: int = 3
    clamp_region: bool = True
    cov_residual_scale: float = 0.6
    cov_height_bias_px: float = 0.01
    cov_correlation_floor: float = 0.01
    cov_narrow_bar_px: float = 0.6
    cov_corner_floor_px: float = 0.01
    resolve_readings: bool = True
    reading_contrast: float = 10.0

    def __post_init__(self) -> None:
        for name, cls in (("edges", EdgeOptions), ("chains", ChainOptions), ("quads", QuadOptions),
                          ("match", MatchOptions), ("refine", RefineOptions),
                          ("side_lines", SideLineOptions)):
            if not isinstance(getattr(self, name), cls):
                raise TypeError(f"DetectorOptions.{name} must be a {cls.__name__}")
        if not self.max_rms_px > 0:
            raise ValueError(f"DetectorOptions.max_rms_px must be positive, got {self.max_rms_px}")
        if int(self.match_attempts) != self.match_attempts or self.match_attempts < 1:
            raise ValueError("DetectorOptions.match_attempts must be a positive integer")
        if not np.isfinite(self.min_altitude_m):
            raise ValueError("DetectorOptions.min_altitude_m must be finite")
        if not self.cov_narrow_bar_px >= 0.0:
            raise ValueError("DetectorOptions.cov_narrow_bar_px must be >= 0")
        if not (np.isfinite(self.cov_corner_floor_px) and self.cov_corner_floor_px > 0.0):
            raise ValueError("DetectorOptions.cov_corner_floor_px must be positive and finite, "
                             f"got {self.cov_corner_floor_px}")
        if not np.isfinite(self.reading_contrast):
            raise ValueError("DetectorOptions.reading_contrast must be finite")


def _nan(*shape: int) -> np.ndarray:
    return np.full(shape, np.nan)


@dataclass(frozen=True, eq=False)
class Detection:
    """Result of :meth:`MarkerDetector.detect` for one image.

    Attributes:
        detected: whether the marker was found.
        reason: why not (``""`` when detected).
        R_CtoR: (3, 3) camera attitude in R (NaN when not detected).
        p_CinR_m: (3,) camera position in R, m (NaN when not detected).
        cov_pose: (6, 6) covariance in the GTSAM ``Pose3`` tangent ``[rotation rad, translation
            m]`` of ``(R_CtoR, p_CinR)`` (docs/frames.md).
        uv_key_px: (3, 2) undistorted key features: left runway corner ``(-W/2, 0, 0)``, right
            corner ``(+W/2, 0, 0)``, vanishing point of the side lines.
        cov_key: (6, 6) covariance of ``uv_key_px.ravel()``, px^2.
        corners_px: (B, 4, 2) undistorted bar corners, per bar near-left, near-right, far-right,
            far-left; NaN for a bar not found.
        cov_corners_px2: (B, 4, 2, 2) their covariances, px^2.
        cost: representation-matching cost (``inf`` when there was no match).
        rms_px: rms reprojection error of the corners under the pose, px.
        n_candidates: bar candidates (quadrangles) found in the image.
        n_bars: bars refined and used for the pose.
        side_lines: the runway edges found around the marker (undistorted px segments, the
            input of :func:`vision.uncalibrated.estimate`); not found when not detected.
    """

    detected: bool
    reason: str
    R_CtoR: np.ndarray
    p_CinR_m: np.ndarray
    cov_pose: np.ndarray
    uv_key_px: np.ndarray
    cov_key: np.ndarray
    corners_px: np.ndarray
    cov_corners_px2: np.ndarray
    cost: float
    rms_px: float
    n_candidates: int
    n_bars: int
    side_lines: SideLines = field(default_factory=lambda: SideLines.missing("not detected"))

    @staticmethod
    def rejected(reason: str, n_bars_marker: int, cost: float = float("inf"),
                 n_candidates: int = 0) -> Detection:
        """A not-detected result with ``reason`` (all arrays NaN)."""
        return Detection(False, reason, _nan(3, 3), _nan(3), _nan(6, 6), _nan(3, 2), _nan(6, 6),
                         _nan(n_bars_marker, 4, 2), _nan(n_bars_marker, 4, 2, 2), float(cost),
                         float("nan"), int(n_candidates), 0)


class MarkerDetector:
    """Threshold-marker detector for one camera and one marker (seed 000).

    Args:
        camera: ``datasets.camera.Camera`` (intrinsics with distortion; extrinsics unused).
        marker: ``datasets.runway.Marker``.
        options: :class:`DetectorOptions`.
    """

    def __init__(self, camera: Camera, marker: Marker,
                 options: DetectorOptions = DetectorOptions()) -> None:
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a datasets.camera.Camera, got {type(camera)}")
        if not isinstance(marker, Marker):
            raise TypeError(f"marker must be a datasets.runway.Marker, got {type(marker)}")
        # the compiled kernels are loaded here (once per process), not by the first frame
        warm_up_kernels()
        self.camera = camera
        self.marker = marker
        self.options = options
        self._K = camera.intrinsics.K
        self._x_centre_m = np.array([0.5 * (b.x_left_m + b.x_right_m) for b in marker.bars])
        self._width_m = np.array([b.width_m for b in marker.bars])
        self._corners_inR_m = marker.corners_inR_m()

    def detect(self, image: object) -> Detection:
        """Detect the marker in ``image`` ((H, W) or (H, W, 3) BGR; see :mod:`vision.image`)."""
        B = self.marker.n_bars
        try:
            gray = to_gray_u8(image)
        except ImageError as exc:
            return Detection.rejected(f"bad image: {exc}", B)
        cam = self.camera.intrinsics
        if gray.shape != (cam.height_px, cam.width_px):
            return Detection.rejected(
                f"bad image: {gray.shape[1]} x {gray.shape[0]} px, but camera "
                f"{self.camera.name!r} is {cam.width_px} x {cam.height_px} px", B)
        o = self.options
        quads = self.candidates(gray)
        # A match the top view refutes (a look-alike group of marks, e.g. further down the
        # runway) is dropped and the next-best route tried, up to o.match_attempts times.
        active = np.ones(len(quads), bool)
        refined = ok = match = None
        try:
            for _ in range(int(o.match_attempts)):
                idx = np.nonzero(active)[0]
                sub = Quads(quads.corners_px[idx], quads.beyond_px[idx], quads.unequal_sides[idx],
                            tuple(quads.sides[i] for i in idx))
                m = match_marker(sub, self._x_centre_m, self._width_m, o.match)
                if not m.accepted:
                    break
                m = replace(m, assignment=np.where(m.assignment >= 0,
                                                   idx[np.maximum(m.assignment, 0)], -1),
                            n_candidates=len(quads))
                # the reading under which the image shows the most bars is refined first
                # (vision.refine.reading_order; a symmetric pattern's readings tie in the DP)
                readings = self._shifted_assignments(m.assignment)
                first = reading_order(gray, self.camera, self.marker, quads.corners_px,
                                      readings, o.refine)[0]
                m = replace(m, assignment=readings[first])
                match = m
                refined, ok = self._verified_refinement(gray, quads, m.assignment)
                if ok.sum() >= B - B // 2:
                    break
                active[m.assignment[m.assignment >= 0]] = False
            if match is None:
                return Detection.rejected(f"no marker: {m.reason}", B, m.cost, len(quads))
            if ok is None or ok.sum() < B - B // 2:
                n_ok = 0 if ok is None else int(ok.sum())
                return Detection.rejected(
                    f"no marker: only {n_ok} of {B} bars refined", B, match.cost, len(quads))
            if o.resolve_readings:
                refined, ok, why = self._resolve_reading(gray, refined, ok)
                if why:
                    return Detection.rejected(why, B, match.cost, len(quads))
            P = self._corners_inR_m[ok].reshape(-1, 3)
            uv = refined.corners_px[ok].reshape(-1, 2)
            cov_uv = refined.cov_px2[ok].reshape(-1, 2, 2)
            fit = self._best_pose(refined.H_RtoU, P, uv, cov_uv)
        except (PoseError, np.linalg.LinAlgError) as exc:
            cost = match.cost if match is not None else float("inf")
            return Detection.rejected(f"no pose: {exc}", B, cost, len(quads))
        if fit.rms_px > o.max_rms_px:
            return Detection.rejected(
                f"no marker: reprojection rms {fit.rms_px:.2f} px above {o.max_rms_px} px", B,
                match.cost, len(quads))
        if -fit.p_CinR_m[1] < o.min_altitude_m or fit.p_CinR_m[2] >= 0.0:
            return Detection.rejected(
                f"no marker: implausible pose (camera at {np.round(fit.p_CinR_m, 1).tolist()} m "
                "in R, below the runway or past the bars)", B, match.cost, len(quads))
        # the reported corner covariances carry the covariance model's floors (not used as PnP
        # weights: the estimate stays the same)
        cov_c_all = _model_corner_cov(refined.cov_px2, refined.corners_px, o)
        cov_uv_model = cov_c_all[ok].reshape(-1, 2, 2)
        cov_pose = consistent_pose_covariance(
            self._K, fit.R_CtoR, fit.p_CinR_m, P, uv, cov_uv_model, o.cov_residual_scale,
            o.cov_height_bias_px, o.cov_correlation_floor)
        fit = replace(fit, cov_pose=cov_pose)
        W = self.marker.runway_width_m
        uv_key = key_features(self._K, fit.R_CtoR, fit.p_CinR_m, W)
        Jk = key_features_jacobian(self._K, fit.R_CtoR, fit.p_CinR_m, W)
        cov_key = Jk @ fit.cov_pose @ Jk.T
        corners = np.where(ok[:, None, None], refined.corners_px, np.nan)
        cov_c = np.where(ok[:, None, None, None], cov_c_all, np.nan)
        R_RtoC = fit.R_CtoR.T
        H = self._K @ np.column_stack([R_RtoC[:, 0], R_RtoC[:, 2], -R_RtoC @ fit.p_CinR_m])
        sides = detect_side_lines(gray, self.camera, self.marker, H / H[2, 2], o.side_lines)
        return Detection(True, "", fit.R_CtoR, fit.p_CinR_m, fit.cov_pose, uv_key,
                         0.5 * (cov_key + cov_key.T), corners, cov_c, float(match.cost),
                         fit.rms_px, len(quads), int(ok.sum()), sides)

    def candidates(self, gray: np.ndarray) -> Quads:
        """Stages 1-3 on a grayscale image: the bar candidates.

        The row scan and its LEFT / RIGHT segments come first; the transposed-image scan (TOP /
        BOTTOM) then runs only where a horizontal segment can clamp one of their pairs
        (:func:`vision.quads.clamp_region`), unless ``options.clamp_region`` is off.
        """
        o = self.options
        rows = row_scan(gray, o.edges)
        left, right = chain_segments_many([rows[EdgeKind.LEFT], rows[EdgeKind.RIGHT]], o.chains)
        pairs = side_pairs(left, right, o.quads)
        if pairs[0].size == 0:
            return Quads.empty()
        region = (clamp_region(left, right, *pairs, gray.shape, o.quads)
                  if o.clamp_region else None)
        cols = column_scan(gray, o.edges, region)
        top, bottom = chain_segments_many([cols[EdgeKind.TOP], cols[EdgeKind.BOTTOM]], o.chains)
        return find_quads(left, right, top, bottom, o.quads, pairs)

    def _best_pose(self, H_RtoU: np.ndarray, P: np.ndarray, uv: np.ndarray,
                   cov_uv: np.ndarray) -> PoseFit:
        """Planar PnP from the homography decomposition and from both IPPE solutions; the fit
        with the smallest rms among those with the camera above the runway and before the bars
        (the other, mirrored, solution of a distant marker is discarded)."""
        starts = []
        try:
            starts.append(pose_from_homography(H_RtoU, self._K))
        except PoseError:
            pass
        starts.extend(ippe_poses(self._K, P, uv))
        best: PoseFit | None = None
        error = "no initial pose"
        fits: list[PoseFit] = []
        for R0, p0 in starts:
            # a start next to a pose already refined converges to it: not refined again
            if any(_near(R0, p0, f.R_CtoR, f.p_CinR_m) for f in fits):
                continue
            try:
                fit = refine_pose(self._K, R0, p0, P, uv, cov_uv)
            except (PoseError, np.linalg.LinAlgError) as exc:
                error = str(exc)
                continue
            fits.append(fit)
            plausible = (-fit.p_CinR_m[1] >= self.options.min_altitude_m
                         and fit.p_CinR_m[2] < 0.0)
            if plausible and (best is None or fit.rms_px < best.rms_px):
                best = fit
            elif best is None and not plausible:
                error = (f"implausible pose (camera at {np.round(fit.p_CinR_m, 1).tolist()} m "
                         "in R, below the runway or past the bars)")
        if best is None:
            raise PoseError(error)
        return best

    def _shifted_assignments(self, assignment: np.ndarray) -> list[np.ndarray]:
        """The match, and the same candidates moved by whole bars where the pattern allows.

        A match with missing bars can be ambiguous: in ``septfonds`` (spacings 4.5, 4.5, 6, 4.5,
        4.5 m) bars 3-5 fit pattern positions 0-2 as well. Every shift that keeps the matched
        candidates on pattern positions with the same ``R_WD`` ratios (within 5 %) is returned.
        """
        B = len(assignment)
        pos = np.nonzero(assignment >= 0)[0]
        out = [assignment]
        if len(pos) == B:
            return out
        ratios = (self._x_centre_m[pos[1:]] - self._x_centre_m[pos[:-1]]) / self._width_m[pos[1:]]
        for shift in range(-B + 1, B):
            new = pos + shift
            if shift == 0 or new.min() < 0 or new.max() >= B:
                continue
            r = (self._x_centre_m[new[1:]] - self._x_centre_m[new[:-1]]) / self._width_m[new[1:]]
            if np.all(np.abs(r - ratios) <= 0.05 * np.abs(ratios)):
                moved = np.full(B, -1)
                moved[new] = assignment[pos]
                out.append(moved)
        return out

    def _verified_refinement(self, gray: np.ndarray, quads, assignment: np.ndarray):
        """Stage 5 for each reading of the match; the one confirming the most bars wins. Ties
        (the missing bars fall on plain ground in each reading) go to the reading under which
        the side-line detector finds more straight runway edges at ``x_R = +-W/2`` (either
        contrast), then to the DP's own reading."""
        B = self.marker.n_bars
        cam = self.camera.intrinsics
        best = None
        for hyp in self._shifted_assignments(assignment):
            found = hyp >= 0
            uv0 = cam.undistort_pixels(quads.corners_px[hyp[found]])
            try:
                H0 = homography_from_points(self._corners_inR_m[found][:, :, [0, 2]], uv0)
                refined = refine_corners(gray, self.camera, self.marker, H0, self.options.refine)
            except PoseError:
                continue
            ok = np.all(np.isfinite(refined.corners_px.reshape(B, -1)), axis=1)
            ok &= np.all(np.isfinite(refined.cov_px2.reshape(B, -1)), axis=1)
            score: tuple[int, int] = (int(ok.sum()), 0)
            if best is not None and score[0] == best[2][0]:
                if best[2][1] < 0:  # score the incumbent's side lines only when needed
                    best = (best[0], best[1],
                            (best[2][0], self._edge_score(gray, best[0].H_RtoU)))
                score = (score[0], self._edge_score(gray, refined.H_RtoU))
            elif best is None:
                score = (score[0], -1)
            if best is None or score > best[2]:
                best = (refined, ok, score)
            if score[0] == B:
                # every bar confirmed: no other reading can confirm more, and one that confirms
                # all as well would need bright bars at pattern positions beyond the marker
                # (the readings are shifts by whole bars); the DP's reading comes first
                break
        if best is None:  # no reading left a bar in the top view: the match is refuted
            return None, np.zeros(B, bool)
        return best[0], best[1]

    def _resolve_reading(self, gray: np.ndarray, refined: Refined, ok: np.ndarray
                         ) -> tuple[Refined, np.ndarray, str]:
        """The reading of the refined bars the image supports: ``(refined, ok, "")``, or a
        not-detected reason when another reading is supported as well.

        With some bars not refined the same refined bars can be read as other bars of the
        pattern (:meth:`_pattern_shifts`); both readings confirm the same bars and fit them
        equally well (far away, 3-4 bars of 2-3 px, the reprojection rms says nothing). Under
        each reading every pattern position is scored by its contrast in the top view
        (:func:`vision.refine.shifted_contrasts`): a position shows a bar when the contrast is
        at least ``options.reading_contrast``. The reading showing the most bars wins (another
        reading is refined again under its homography, or relabelled if that confirms fewer
        bars); among readings showing as many, the one under which more straight runway edges
        are found (:meth:`_edge_score`); a tie left after that is ambiguous and rejected.
        """
        shifts = self._pattern_shifts(ok)
        if shifts.size == 0:
            return refined, ok, ""
        o = self.options
        d_all = np.r_[0.0, shifts]  # reading 0: the one the verification chose
        C = shifted_contrasts(gray, self.camera, self.marker, refined.H_RtoU, d_all, o.refine)
        shown = np.sum(C >= o.reading_contrast, axis=1)
        top = np.nonzero(shown == shown.max())[0]
        edges = np.zeros(len(d_all), int)
        if top.size > 1:
            # as many bars under several readings (e.g. half the marker seen, the other half's
            # positions on plain ground either way): the runway edges decide, if they can
            for i in top:
                edges[i] = self._edge_score(gray, refined.H_RtoU @ _x_shift(d_all[i]))
            top = top[edges[top] == edges[top].max()]
        if top.size > 1:
            bars = np.nonzero(ok)[0].tolist()
            readings = " or ".join(str(self._moved_indices(ok, d_all[i]).tolist())
                                   for i in top[:2])
            return refined, ok, (
                f"no marker: ambiguous reading (refined bars {bars} read as bars {readings}: "
                f"{int(shown.max())} of {self.marker.n_bars} pattern positions show a bar and "
                f"{int(edges[top[0]])} of 2 runway edges are found under both)")
        if top[0] == 0:
            return refined, ok, ""
        return (*self._moved_refinement(gray, refined, ok, float(d_all[top[0]])), "")

    def _moved_indices(self, ok: np.ndarray, d: float) -> np.ndarray:
        """The bar indices of the ``ok`` bars under the reading shifted by ``d`` m."""
        xc = self._x_centre_m
        return np.array([int(np.argmin(np.abs(xc - (xc[i] + d)))) for i in np.nonzero(ok)[0]])

    def _moved_refinement(self, gray: np.ndarray, refined: Refined, ok: np.ndarray, d: float
                          ) -> tuple[Refined, np.ndarray]:
        """The refinement under the reading shifted by ``d`` m: refined again from the moved
        homography ``H(x) -> H(x - d)``; if that confirms fewer bars, the same corners with the
        bars relabelled."""
        B = self.marker.n_bars
        H_moved = refined.H_RtoU @ _x_shift(d)
        new_idx = self._moved_indices(ok, d)
        corners = np.full_like(refined.corners_px, np.nan)
        cov = np.full_like(refined.cov_px2, np.nan)
        sig = np.full_like(refined.edge_sigma_px, np.nan)
        old_idx = np.nonzero(ok)[0]
        corners[new_idx], cov[new_idx] = refined.corners_px[old_idx], refined.cov_px2[old_idx]
        sig[new_idx] = refined.edge_sigma_px[old_idx]
        ok_moved = np.zeros(B, bool)
        ok_moved[new_idx] = True
        relabelled = Refined(corners, cov, H_moved, sig)
        try:
            again = refine_corners(gray, self.camera, self.marker, H_moved, self.options.refine)
        except PoseError:
            return relabelled, ok_moved
        ok_again = np.all(np.isfinite(again.corners_px.reshape(B, -1)), axis=1)
        ok_again &= np.all(np.isfinite(again.cov_px2.reshape(B, -1)), axis=1)
        if ok_again.sum() >= ok_moved.sum():
            return again, ok_again
        return relabelled, ok_moved

    def _pattern_shifts(self, confirmed: np.ndarray) -> np.ndarray:
        """Shifts ``d`` (m along ``x_R``, nonzero) that move every ``confirmed`` bar onto a bar
        of the same width (centres and widths within 5 % of the width): the other readings of
        the same refined bars. In ``septfonds`` e.g. bars 0, 1, 3, 4 read as 1, 2, 4, 5
        (``d = 4.5`` m) or bars 0-2 as 3-5 (``d = 15`` m)."""
        xc, w = self._x_centre_m, self._width_m
        pos = np.nonzero(confirmed)[0]
        if pos.size == 0 or pos.size == len(xc):  # none, or all: no other reading
            return np.zeros(0)
        out = []
        for d in np.unique(np.round(xc - xc[pos[0]], 9)):
            if d == 0.0:
                continue
            moved = xc[pos][:, None] + d
            hit = (np.abs(moved - xc[None, :]) <= 0.05 * w[None, :]) & (
                np.abs(w[pos][:, None] - w[None, :]) <= 0.05 * w[None, :])
            if np.all(hit.any(axis=1)):
                out.append(float(d))
        return np.array(out)

    def _edge_score(self, gray: np.ndarray, H_RtoU: np.ndarray) -> int:
        """Runway edges (0-2) found straight (rms < 0.5 px) at ``x_R = +-W/2`` under
        ``H_RtoU``, either contrast."""
        sides = detect_side_lines(gray, self.camera, self.marker, H_RtoU,
                                  replace(self.options.side_lines, polarity=Polarity.ANY))
        return sum(int(s.found and s.rms_px < 0.5) for s in (sides.left, sides.right))


def _model_corner_cov(cov_px2: np.ndarray, corners_px: np.ndarray,
                      options: DetectorOptions) -> np.ndarray:
    """(B, 4, 2, 2) reported corner covariances, px^2: the refinement's ``cov_px2`` (line fits
    plus ``options.refine.corner_sigma_floor_px^2 I``) with that isotropic floor replaced by
    ``options.cov_corner_floor_px^2 I``, plus the narrow-bar floor (a model error common to a
    whole side edge) of :func:`_narrow_bar_floor`."""
    d = options.cov_corner_floor_px**2 - options.refine.corner_sigma_floor_px**2
    return (cov_px2 + d * np.eye(2)
            + _narrow_bar_floor(corners_px, options.cov_narrow_bar_px))


def _narrow_bar_floor(corners_px: np.ndarray, floor_px: float) -> np.ndarray:
    """(B, 4, 2, 2) covariance ``(floor_px / w)^2 u u^T`` for every corner of a bar whose near
    edge is ``w`` px long in direction ``u`` (0 for a bar not found)."""
    edge = corners_px[:, 1] - corners_px[:, 0]
    w = np.linalg.norm(edge, axis=-1)
    ok = np.isfinite(w) & (w > 1e-9)
    u = np.where(ok[:, None], edge, 0.0) / np.where(ok, w, 1.0)[:, None]
    var = np.where(ok, (floor_px / np.where(ok, w, 1.0)) ** 2, 0.0)
    return np.broadcast_to((var[:, None, None] * u[:, :, None] * u[:, None, :])[:, None],
                           corners_px.shape[:2] + (2, 2))


def _x_shift(d_m: float) -> np.ndarray:
    """Homography of the marker plane ``(x, z) -> (x - d_m, z)``: ``H @ _x_shift(d)`` is the
    reading of ``H`` with the marker moved by ``d_m`` along ``x_R``."""
    return np.array([[1.0, 0.0, -float(d_m)], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def _near(R0: np.ndarray, p0: np.ndarray, R1: np.ndarray, p1: np.ndarray) -> bool:
    """Whether two poses differ by less than 1 mrad and 0.1 % of the distance to the origin."""
    c = np.clip(0.5 * (np.trace(R0.T @ R1) - 1.0), -1.0, 1.0)
    scale = max(float(np.linalg.norm(p1)), 1.0)
    return bool(np.arccos(c) < 1e-3 and np.linalg.norm(p0 - p1) < 1e-3 * scale)


def detection_to_vision_fix(detection: Detection, t_ns: int, arrival_t_ns: int, camera: str,
                            frame_id: int) -> VisionFix:
    """The ``VisionFix`` record of a detection.

    Args:
        detection: a detected :class:`Detection`.
        t_ns: exposure centre (capture time), ns.
        arrival_t_ns: when the result is available (``>= t_ns``), ns.
        camera: camera name.
        frame_id: frame number.

    Raises:
        ValueError: for a not-detected result (there is no fix to report).
    """
    if not detection.detected:
        raise ValueError(f"no VisionFix for a frame without detection ({detection.reason})")
    return VisionFix(
        t_ns=int(t_ns), arrival_t_ns=int(arrival_t_ns), camera=camera, frame_id=int(frame_id),
        p_CinR_m=detection.p_CinR_m, q_CtoR_wxyz=quat_wxyz_from_R(detection.R_CtoR),
        cov_pose=detection.cov_pose, uv_key_px=detection.uv_key_px, cov_key=detection.cov_key,
        corners_px=detection.corners_px, match_cost=detection.cost,
    )
