"""Detector stage 6: camera pose, key features, covariances, and the three-point pose.

Everything here works in **undistorted** pixels (the ideal pinhole camera with the same ``K``).

* :func:`homography_from_points` -- ``H_RtoU`` mapping marker-plane points ``(x_R, z_R, 1)`` to
  undistorted pixels (normalised DLT refined by least squares on the reprojection error, as
  ``cv2.findHomography`` with all points; compiled in :mod:`vision.kernels`).
* :func:`pose_from_homography` -- decomposition of seed 000 eq. (2): for points on ``Y_R = 0``,
  ``p_C = R_RtoC (x, 0, z) + t``, so ``K^-1 H ~ [r1 r3 t]``; the columns are scaled to unit length,
  ``r2 = r3 x r1`` and the matrix projected onto SO(3). With the plane known and the camera in
  front of it the solution is unique (``cv2.decomposeHomographyMat`` would return four).
* :func:`ippe_poses` -- the two solutions of ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE)``: far from
  the marker the planar pose is nearly ambiguous (a mirrored tilt fits almost as well), so the
  detector refines every candidate and keeps the plausible one with the smallest error.
* :func:`refine_pose` -- planar PnP: weighted Gauss-Newton on the reprojection error of the bar
  corners in the GTSAM ``Pose3`` tangent of ``(R_CtoR, p_CinR)`` (right perturbation:
  ``R = R^ Exp(dtheta)``, ``p = p^ + R^ dt``; docs/frames.md). Its covariance is
  ``(sum J_i^T Sigma_i^-1 J_i)^-1`` with ``Sigma_i`` the 2 x 2 covariance of corner i.
* :func:`key_features` / :func:`key_features_jacobian` -- the three key image features: runway
  corners ``(-W/2, 0, 0)``, ``(+W/2, 0, 0)`` and the vanishing point of direction ``(0, 0, 1)``;
  their covariance is ``J_k P J_k^T``.
* :func:`three_point_pose` -- seed 000 eqs. (3)-(4): the pose from the two runway corners and the
  vanishing point alone, given the width ``D``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from datasets.frames import skew
from vision.kernels import homography_lsq, pnp_gauss_newton

__all__ = [
    "PoseError", "PoseFit", "project_inR", "homography_from_points", "pose_from_homography",
    "refine_pose", "key_features", "key_features_jacobian", "three_point_pose",
    "pose_point_jacobian", "ippe_poses", "consistent_pose_covariance",
]

#: marker-plane frame P used with IPPE (points (x_R, z_R, 0)): columns are X_P, Y_P, Z_P in R
_R_PtoR = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class PoseError(ValueError):
    """The points do not determine a pose (too few, degenerate, or behind the camera)."""


def project_inR(K: np.ndarray, R_CtoR: np.ndarray, p_CinR_m: np.ndarray, P_inR_m: np.ndarray
                ) -> np.ndarray:
    """Undistorted pixels (n, 2) of points (n, 3) in R: ``K R_CtoR^T (P - p)``."""
    p_C = (np.asarray(P_inR_m, float) - p_CinR_m) @ R_CtoR
    uvw = p_C @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return uvw[:, :2] / uvw[:, 2:3]


def homography_from_points(xz_inR_m: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """``H_RtoU`` (3, 3), ``H[2, 2] = 1``: ``(x_R, z_R, 1) -> s (u, v, 1)`` (undistorted px).

    Raises:
        PoseError: fewer than 4 points or a degenerate configuration.
    """
    src = np.asarray(xz_inR_m, np.float64).reshape(-1, 2)
    dst = np.asarray(uv_px, np.float64).reshape(-1, 2)
    ok = np.all(np.isfinite(src), axis=1) & np.all(np.isfinite(dst), axis=1)
    if ok.sum() < 4:
        raise PoseError(f"a homography needs 4 points, got {int(ok.sum())}")
    # what cv2.findHomography(src, dst, 0) computes (normalised DLT, then least squares on the
    # reprojection error), compiled: ~5x less time for the 8-24 marker corners
    try:
        H, good = homography_lsq(np.ascontiguousarray(src[ok]), np.ascontiguousarray(dst[ok]), 20)
    except np.linalg.LinAlgError:
        good = False
    if not good or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-15:
        raise PoseError("degenerate point configuration for the homography")
    return H / H[2, 2]


def pose_from_homography(H_RtoU: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R_CtoR, p_CinR_m)`` from ``H_RtoU`` (seed 000 eq. 2).

    Raises:
        PoseError: when ``H`` is singular.
    """
    M = np.linalg.solve(K, H_RtoU)
    n1, n3 = np.linalg.norm(M[:, 0]), np.linalg.norm(M[:, 1])
    if n1 < 1e-15 or n3 < 1e-15:
        raise PoseError("singular homography")
    lam = 2.0 / (n1 + n3)
    if M[2, 2] * lam < 0:  # the marker origin must be in front of the camera (t_z > 0)
        lam = -lam
    r1, r3, t = lam * M[:, 0], lam * M[:, 1], lam * M[:, 2]
    r2 = np.cross(r3, r1)
    U, _, Vt = np.linalg.svd(np.column_stack([r1, r2, r3]))
    R_RtoC = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    R_CtoR = R_RtoC.T
    return R_CtoR, -R_CtoR @ t


def ippe_poses(K: np.ndarray, P_inR_m: np.ndarray, uv_px: np.ndarray
               ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Both IPPE solutions ``[(R_CtoR, p_CinR_m), ...]`` for points on the plane ``Y_R = 0``
    (undistorted pixels, so no distortion coefficients); empty if OpenCV finds none."""
    P = np.asarray(P_inR_m, np.float64)
    obj = (P @ _R_PtoR)  # coordinates in P: (x_R, z_R, -y_R) = (x_R, z_R, 0)
    ok, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj.reshape(-1, 1, 3),
                                              np.asarray(uv_px, np.float64).reshape(-1, 1, 2),
                                              K, None, flags=cv2.SOLVEPNP_IPPE)
    out = []
    for rv, tv in zip(rvecs, tvecs):
        R_PtoC, _ = cv2.Rodrigues(rv)
        R_CtoR = (R_PtoC @ _R_PtoR.T).T
        out.append((R_CtoR, -R_CtoR @ np.asarray(tv, float).ravel()))
    return out


def pose_point_jacobian(K: np.ndarray, R_CtoR: np.ndarray, p_CinR_m: np.ndarray,
                        P_inR_m: np.ndarray) -> np.ndarray:
    """``J_uv_pose`` (n, 2, 6): undistorted pixels w.r.t. the Pose3 tangent ``[dtheta, dt]``.

    ``p_C = Exp(-dtheta) R^T (P - p - R dt)``, so ``d p_C / d dtheta = [p_C]x`` and
    ``d p_C / d dt = -I``, chained with the pinhole Jacobian.
    """
    p_C = (np.asarray(P_inR_m, float) - p_CinR_m) @ R_CtoR
    X, Y, Z = p_C[:, 0], p_C[:, 1], p_C[:, 2]
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    J_uv_pC = np.zeros((len(p_C), 2, 3))
    J_uv_pC[:, 0, 0] = fx / Z
    J_uv_pC[:, 0, 1] = s / Z
    J_uv_pC[:, 0, 2] = -(fx * X + s * Y) / Z**2
    J_uv_pC[:, 1, 1] = fy / Z
    J_uv_pC[:, 1, 2] = -fy * Y / Z**2
    J_pC = np.zeros((len(p_C), 3, 6))
    J_pC[:, 0, 1], J_pC[:, 0, 2] = -Z, Y  # [p_C]x, all points at once
    J_pC[:, 1, 0], J_pC[:, 1, 2] = Z, -X
    J_pC[:, 2, 0], J_pC[:, 2, 1] = -Y, X
    J_pC[:, :, 3:] = -np.eye(3)
    return J_uv_pC @ J_pC


@dataclass(frozen=True)
class PoseFit:
    """Result of :func:`refine_pose`.

    Attributes:
        R_CtoR: (3, 3) camera attitude in R.
        p_CinR_m: (3,) camera position in R, m.
        cov_pose: (6, 6) covariance in the Pose3 tangent ``[rotation (rad), translation (m)]``.
        rms_px: rms reprojection error, px.
        iterations: Gauss-Newton iterations run.
    """

    R_CtoR: np.ndarray
    p_CinR_m: np.ndarray
    cov_pose: np.ndarray
    rms_px: float
    iterations: int


def refine_pose(K: np.ndarray, R_CtoR: np.ndarray, p_CinR_m: np.ndarray, P_inR_m: np.ndarray,
                uv_px: np.ndarray, cov_uv_px2: np.ndarray, max_iterations: int = 10,
                tol: float = 1e-10) -> PoseFit:
    """Weighted Gauss-Newton planar PnP from an initial pose.

    Args:
        K: (3, 3) camera matrix.
        R_CtoR, p_CinR_m: initial pose.
        P_inR_m: (n, 3) points in R (n >= 4, on the marker plane).
        uv_px: (n, 2) measured undistorted pixels.
        cov_uv_px2: (n, 2, 2) covariance of each measurement, px^2.

    Raises:
        PoseError: if the normal matrix is singular or a point goes behind the camera.
    """
    # C-contiguous float64 throughout: one compiled specialisation of the kernel
    R, p = np.ascontiguousarray(R_CtoR, float), np.ascontiguousarray(p_CinR_m, float)
    P = np.ascontiguousarray(P_inR_m, float)
    uv = np.ascontiguousarray(uv_px, float)
    W = np.ascontiguousarray(np.linalg.inv(np.asarray(cov_uv_px2, float)))
    # the iterations in one compiled loop (vision.kernels): per iteration the normal equations
    # of all points, the solve and the Pose3 update, as the numpy formulation
    # (pose_point_jacobian, project_inR) would do them in ~40 small array operations
    try:
        R, p, it, info, ss, status = pnp_gauss_newton(
            np.ascontiguousarray(K, float), R, p, P, uv, W, int(max_iterations), float(tol))
    except np.linalg.LinAlgError:
        raise PoseError("singular normal matrix in planar PnP") from None
    if status == 1:
        raise PoseError("a marker point is behind the camera")
    cond = np.linalg.cond(info)
    if not np.isfinite(cond) or cond > 1e15:
        raise PoseError("planar PnP information matrix is singular")
    cov = np.linalg.inv(info)
    cov = 0.5 * (cov + cov.T)
    rms = float(np.sqrt(ss / len(P)))
    return PoseFit(R, p, cov, rms, it)


def key_features(K: np.ndarray, R_CtoR: np.ndarray, p_CinR_m: np.ndarray,
                 runway_width_m: float) -> np.ndarray:
    """(3, 2) undistorted pixels: left corner, right corner, side-line vanishing point."""
    half = 0.5 * runway_width_m
    corners = project_inR(K, R_CtoR, p_CinR_m, np.array([[-half, 0, 0], [half, 0, 0.0]]))
    vp = K @ (R_CtoR.T @ np.array([0.0, 0.0, 1.0]))
    return np.vstack([corners, vp[:2] / vp[2]])


def key_features_jacobian(K: np.ndarray, R_CtoR: np.ndarray, p_CinR_m: np.ndarray,
                          runway_width_m: float) -> np.ndarray:
    """``J_key_pose`` (6, 6): ``key_features(...).ravel()`` w.r.t. the Pose3 tangent."""
    half = 0.5 * runway_width_m
    J = np.zeros((6, 6))
    J[:4] = pose_point_jacobian(K, R_CtoR, p_CinR_m,
                                np.array([[-half, 0, 0], [half, 0, 0.0]])).reshape(4, 6)
    # vanishing point: direction d_C = Exp(-dtheta) R^T e_z, d d_C / d dtheta = [d_C]x
    d_C = R_CtoR.T @ np.array([0.0, 0.0, 1.0])
    X, Y, Z = d_C
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    J_uv_d = np.array([[fx / Z, s / Z, -(fx * X + s * Y) / Z**2], [0.0, fy / Z, -fy * Y / Z**2]])
    J[4:, :3] = J_uv_d @ skew(d_C)
    return J


def three_point_pose(uv_left_px, uv_right_px, uv_vp_px, K: np.ndarray, width_m: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Seed 000 eqs. (3)-(4): pose from the two runway corners and the vanishing point.

    ``r_L, r_R, r_V = K^-1 (u, v, 1)``; depths ``lambda_L, lambda_R`` solve ``t . r_V = 0`` and
    ``t . t = D^2`` with ``t = lambda_R r_R - lambda_L r_L``; then
    ``R_CtoR = [t^; r_V^ x t^; r_V^]`` (rows), ``T_c = (q_L + q_R) / 2`` and
    ``p_CinR = -R_CtoR T_c``. The vanishing-point direction is orthogonalised against ``t`` (the
    two are exactly perpendicular only for noiseless features).

    Raises:
        PoseError: for a degenerate configuration (vanishing point on the corner line, corners
            behind the camera).
    """
    Kinv = np.linalg.inv(K)
    r = [Kinv @ np.array([*np.asarray(x, float), 1.0]) for x in (uv_left_px, uv_right_px,
                                                                  uv_vp_px)]
    r_L, r_R, r_V = r
    den = float(r_R @ r_V)
    if abs(den) < 1e-12:
        raise PoseError("the vanishing point is perpendicular to the right-corner ray")
    a = float(r_L @ r_V) / den  # lambda_R = a lambda_L
    n = np.linalg.norm(a * r_R - r_L)
    if n < 1e-12 or a <= 0:
        raise PoseError("corners and vanishing point give no positive depths")
    lam_L = width_m / n
    q_L, q_R = lam_L * r_L, a * lam_L * r_R
    t = q_R - q_L
    t_hat = t / np.linalg.norm(t)
    v = r_V / np.linalg.norm(r_V)
    v = v - (v @ t_hat) * t_hat
    v /= np.linalg.norm(v)
    R_CtoR = np.vstack([t_hat, np.cross(v, t_hat), v])
    T_c = 0.5 * (q_L + q_R)
    return R_CtoR, -R_CtoR @ T_c



def consistent_pose_covariance(K: np.ndarray, R_CtoR: np.ndarray, p_CinR_m: np.ndarray,
                               P_inR_m: np.ndarray, uv_px: np.ndarray, cov_uv_px2: np.ndarray,
                               residual_scale: float = 0.5, height_bias_px: float = 0.04,
                               correlation_floor: float = 0.01,
                               max_variance_factor: float = 25.0) -> np.ndarray:
    """The planar-PnP pose covariance made consistent with the measured errors.

    ``P0 = (sum J_i^T Sigma_i^-1 J_i)^-1`` (:func:`refine_pose`) takes the corner covariances of
    the line fits at face value. On rendered approaches (docs/vision.md, "Pose covariance") its
    NEES is 10-50 instead of 6, for three reasons, each corrected here:

    1. the corners are noisier than the line fits say (blur, JPEG, worn paint): ``P0`` is scaled
       by the a-posteriori variance factor of the weighted reprojection residuals,
       ``s = clip(residual_scale * chi2 / (2n - 6), 1, max_variance_factor)``. ``chi2 / dof``
       alone over-inflates by about 2 (the residuals of the corners of one bar are not
       independent: four lines make four corners); ``residual_scale`` = 0.5 is that measured
       factor, and the floor 1 keeps the line-fit covariance as the lower bound.
    2. the known systematic error of the edge localisation: bars are measured too tall (near
       edges low, far edges high; a pitch / altitude bias). It is added as a random common
       shift of ``+-height_bias_px / 2`` in v of the near / far corners (corners NL, NR, FR, FL
       per bar), propagated through the least-squares gain ``G = P0 J^T W``: ``+ g g^T``.
    3. with few bars (far range) ``P0`` has near-perfect correlations (yaw / lateral) that the
       errors do not respect: ``+ correlation_floor * diag(P)`` bounds every correlation
       coefficient by ``1 / (1 + correlation_floor)``.

    Args:
        P_inR_m: (n, 3) points, n a multiple of 4 (whole bars, corners NL, NR, FR, FL).
        uv_px, cov_uv_px2: the measurements (n, 2) and their covariances (n, 2, 2).

    Raises:
        numpy.linalg.LinAlgError: for a singular information matrix.
    """
    P = np.asarray(P_inR_m, float)
    uv = np.asarray(uv_px, float)
    W = np.linalg.inv(np.asarray(cov_uv_px2, float))
    J = pose_point_jacobian(K, R_CtoR, p_CinR_m, P)
    info = np.einsum("nai,nab,nbj->ij", J, W, J)
    P0 = np.linalg.inv(info)
    P0 = 0.5 * (P0 + P0.T)
    n = len(P)
    r = uv - project_inR(K, R_CtoR, p_CinR_m, P)
    chi2 = float(np.einsum("na,nab,nb->", r, W, r))
    s = float(np.clip(residual_scale * chi2 / max(2 * n - 6, 1), 1.0, max_variance_factor))
    cov = s * P0
    if height_bias_px > 0:
        b = np.zeros((n, 2))
        near = (np.arange(n) % 4) < 2
        b[near, 1], b[~near, 1] = 0.5 * height_bias_px, -0.5 * height_bias_px
        g = P0 @ np.einsum("nai,nab,nb->i", J, W, b)
        cov = cov + np.outer(g, g)
    if correlation_floor > 0:
        cov = cov + correlation_floor * np.diag(np.diag(cov))
    return 0.5 * (cov + cov.T)
