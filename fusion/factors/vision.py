"""Vision factors: the detector's camera pose in R (loose coupling) and the three key image
features (tight coupling, seed 000 section 2).

Camera pose of a body pose X = (R_BtoN, p_BinN) (``docs/frames.md``), as Pose3 compositions::

    T_CtoR(X) = T_NtoR * X * T_CtoB,   T_NtoR = (R_NtoR, 0),  T_CtoB = (R_BtoC^T, p_CinB)
    R_CtoR = R_NtoR R_BtoN R_BtoC^T,   p_CinR = R_NtoR (p_BinN + R_BtoN p_CinB)

A right perturbation of X moves the camera pose by the adjoint of the mount:
``T_CtoR(X Exp(xi)) = T_CtoR(X) Exp(Ad(T_CtoB^-1) xi)``.

**Pose factor.** The detector reports ``T_meas = (R_CtoR_meas, p_CinR_meas)`` with covariance
``P`` in the tangent of the camera pose (``[rot, trans]`` in C, right perturbation, GTSAM
convention: ``T_true = T_meas Exp(d)``, ``d ~ N(0, P)``). The residual is in that tangent::

    e(X) = Log(T_meas^-1 T_CtoR(X)),    de/dxi = Jr^-1(e) Ad(T_CtoB^-1)

so ``P`` applies directly (``Jr^-1`` = ``Pose3.LogmapDerivative``).

**Key-features factor.** The left and right runway corners ``P_L = (-W/2, 0, 0)``,
``P_R = (+W/2, 0, 0)`` and the vanishing point of the side-line direction ``d = (0, 0, 1)``
(all in R) projected by the ideal pinhole ``K`` (undistorted pixels)::

    q_i = R_BtoC (R_BtoN^T (R_NtoR^T P_i - p_BinN) - p_CinB)       corner i in C
    q_V = R_BtoC R_BtoN^T R_NtoR^T d                               direction in C
    uv(q) = (K q)_{1,2} / q_z
    h(X) = [uv(q_L), uv(q_R), uv(q_V)]   (6-vector, the order of ``VisionFix.uv_key_px.ravel()``)

Residual ``h(X) - z`` with covariance ``VisionFix.cov_key`` (px^2). Jacobians::

    duv/dq = (K_{1,2} - uv e_3^T) / q_z
    dq_i/dxi = R_BtoC [skew(q_i^B), -I],  q_i^B = R_BtoN^T (R_NtoR^T P_i - p_BinN)
    dq_V/dxi = R_BtoC [skew(q_V^B), 0],   q_V^B = R_BtoN^T R_NtoR^T d

With ``J`` invertible and ``cov_key = J_k P J_k^T`` (the simulator's) the information about the
pose is the pose fix's, but the model is not linear along the pose tangent: one Gauss-Newton step
from a linearisation point off by ``delta`` leaves an error of second order in ``delta`` (0.5 deg
and 0.5 m off at 400 m: 0.3-3 cm), where the pose factor's step is exact from any point
(``Log(Exp(e) Exp(-e)) = 0``). In a smoother the key-features coupling is exact only once the
factors are relinearised near the truth (docs/fusion.md, "Noiseless").

**Detector-error state.** With ``error_state = (w_key, L)`` either factor becomes
``r(X, w) = r(X) + L w`` (``w`` a Vector6 key, ``L`` a fixed 6 x 6 matrix; ``dr/dw = L``): the
slowly varying part of the detector's error (``FusionOptions.vision_bias``, ``fusion.graph``
``W(k, j)``, in units of the fix's own standard deviations with ``L L^T = P``); the covariance
given is then the white part only.

**Points behind the camera.** :func:`key_features_model` raises :class:`PointBehindCameraError`
(a ValueError) when a corner has depth ``q_z < MIN_DEPTH_M`` or the vanishing direction has
``q_V,z / |q_V| < MIN_DIRECTION_Z`` (the caller, e.g. the EKF, rejects the fix). Inside an
optimiser, where GTSAM evaluates the factor at arbitrary linearisation points, the factor never
raises: it returns the constant residual :data:`BEHIND_CAMERA_RESIDUAL_PX` (all six components)
with zero Jacobians, a large and clearly recognisable error that carries no gradient.
"""
from __future__ import annotations

import math

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from datasets.runway import VANISHING_DIRECTION_inR
from fusion.factors._common import measurement, pose_parts, rotation, skew, vector
from fusion.noise import DEFAULT_HUBER_THRESHOLD, RobustKernel, noise_model

__all__ = [
    "PointBehindCameraError", "MIN_DEPTH_M", "MIN_DIRECTION_Z", "BEHIND_CAMERA_RESIDUAL_PX",
    "mount_pose", "camera_pose_model", "vision_pose_residual", "key_features_model",
    "vision_pose_factor", "vision_pose_prior_factor", "key_features_factor",
]

#: Smallest depth of a runway corner in front of the camera, m.
MIN_DEPTH_M = 1e-3
#: Smallest optical-axis component of the unit vanishing direction in C.
MIN_DIRECTION_Z = 1e-6
#: Residual (px, each component) the key-features factor returns when a feature is behind.
BEHIND_CAMERA_RESIDUAL_PX = 1e4


class PointBehindCameraError(ValueError):
    """A key feature lies behind the camera (or on its focal plane) at the evaluated pose.

    Attributes:
        feature: ``"left corner"``, ``"right corner"`` or ``"vanishing point"``.
        depth: the feature's depth (m) or direction z component in C.
    """

    def __init__(self, feature: str, depth: float) -> None:
        self.feature = feature
        self.depth = float(depth)
        super().__init__(f"{feature} is behind the camera (z in C = {depth:.6g})")


def mount_pose(R_BtoC: np.ndarray, p_CinB_m: np.ndarray) -> gtsam.Pose3:
    """``T_CtoB`` = Pose3(R_BtoC^T, p_CinB_m): the camera pose in the body frame."""
    return gtsam.Pose3(gtsam.Rot3(np.asarray(R_BtoC).T), np.asarray(p_CinB_m, dtype=float))


def camera_pose_model(
    X: gtsam.Pose3, T_CtoB: gtsam.Pose3, R_NtoR: np.ndarray
) -> tuple[gtsam.Pose3, np.ndarray]:
    """``(T_CtoR, J (6, 6))``: camera pose in R of body pose X and ``d xi_C / d xi_B``."""
    T_NtoR = gtsam.Pose3(gtsam.Rot3(R_NtoR), np.zeros(3))
    T_CtoR = T_NtoR.compose(X).compose(T_CtoB)
    return T_CtoR, T_CtoB.inverse().AdjointMap()


def vision_pose_residual(
    X: gtsam.Pose3, T_CtoB: gtsam.Pose3, R_NtoR: np.ndarray, T_meas: gtsam.Pose3
) -> tuple[np.ndarray, np.ndarray]:
    """``(e (6,), de/dxi (6, 6))`` of the pose factor: ``e = Log(T_meas^-1 T_CtoR(X))``."""
    T_CtoR, J_C = camera_pose_model(X, T_CtoB, R_NtoR)
    e = gtsam.Pose3.Logmap(T_meas.between(T_CtoR))
    return e, gtsam.Pose3.LogmapDerivative(e) @ J_C


def _uv(K: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel ``(K q)_{1,2} / q_z`` and its Jacobian ``(K_{1,2} - uv e_3^T) / q_z``."""
    inv_z = 1.0 / q[2]
    uv = (K[:2] @ q) * inv_z
    J = K[:2].copy()
    J[:, 2] -= uv
    J *= inv_z
    return uv, J


def key_features_model(
    K: np.ndarray, R_BtoN: np.ndarray, p_BinN_m: np.ndarray, R_BtoC: np.ndarray,
    p_CinB_m: np.ndarray, R_NtoR: np.ndarray, key_points_inR: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``(h (6,), J (6, 6))``: predicted key features (undistorted px) and Jacobian.

    Raises:
        PointBehindCameraError: a corner or the vanishing direction is behind the camera.
    """
    h = np.empty(6)
    J = np.empty((6, 6))
    for i, name in enumerate(("left corner", "right corner")):
        q_B = R_BtoN.T @ (R_NtoR.T @ key_points_inR[i] - p_BinN_m)
        q = R_BtoC @ (q_B - p_CinB_m)
        if not q[2] >= MIN_DEPTH_M:
            raise PointBehindCameraError(name, q[2])
        uv, J_uv = _uv(K, q)
        h[2 * i:2 * i + 2] = uv
        J_uvB = J_uv @ R_BtoC
        J[2 * i:2 * i + 2, :3] = J_uvB @ skew(q_B)
        J[2 * i:2 * i + 2, 3:] = -J_uvB
    d_B = R_BtoN.T @ (R_NtoR.T @ VANISHING_DIRECTION_inR)
    d = R_BtoC @ d_B
    if not d[2] >= MIN_DIRECTION_Z * math.sqrt(float(d @ d)):
        raise PointBehindCameraError("vanishing point", d[2])
    uv, J_uv = _uv(K, d)
    h[4:6] = uv
    J[4:6, :3] = J_uv @ R_BtoC @ skew(d_B)
    J[4:6, 3:] = 0.0
    return h, J


def _robust_noise(cov, name: str, robust: RobustKernel, threshold: float):
    try:
        return noise_model(cov, robust, threshold)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None


def _pose_inputs(R_BtoC: ArrayLike, p_CinB_m: ArrayLike, R_NtoR: ArrayLike,
                 R_CtoR_meas: ArrayLike, p_CinR_meas: ArrayLike):
    """Validated (R_NtoR, measured camera pose T_meas in R, camera mount T_CtoB) of a pose fix.

    Raises:
        ValueError: NaN measurement or non-rotation matrices.
    """
    R_BC = rotation(R_BtoC, "R_BtoC")
    R_NR = rotation(R_NtoR, "R_NtoR")
    p_CinR = measurement(p_CinR_meas, 3, "p_CinR_meas")
    R_meas = np.array(R_CtoR_meas, dtype=float)
    if R_meas.shape != (3, 3) or not np.all(np.isfinite(R_meas)):
        raise ValueError("measurement R_CtoR_meas is not a finite 3x3 matrix")
    R_meas = rotation(R_meas, "R_CtoR_meas")
    T_meas = gtsam.Pose3(gtsam.Rot3(R_meas), p_CinR)
    return R_NR, T_meas, mount_pose(R_BC, vector(p_CinB_m, 3, "p_CinB_m"))


def vision_pose_factor(
    x_key: int, R_BtoC: ArrayLike, p_CinB_m: ArrayLike, R_NtoR: ArrayLike,
    R_CtoR_meas: ArrayLike, p_CinR_meas: ArrayLike, cov_pose_6x6: ArrayLike,
    *, robust: RobustKernel = RobustKernel.NONE, threshold: float = DEFAULT_HUBER_THRESHOLD,
    error_state: tuple[int, ArrayLike] | None = None,
) -> gtsam.NonlinearFactor:
    """Measured camera pose in R as a constraint on body pose ``x_key`` (see module docstring).

    With ``error_state = (w_key, L)`` the residual is ``e(X) + L w`` (module docstring,
    "Detector-error state") and ``cov_pose_6x6`` is its white part.

    Raises:
        ValueError: NaN measurement, non-rotation matrices, singular covariance, ``L`` not a
            finite 6 x 6 matrix.
    """
    R_NR, T_meas, T_CtoB = _pose_inputs(R_BtoC, p_CinB_m, R_NtoR, R_CtoR_meas, p_CinR_meas)
    model = _robust_noise(cov_pose_6x6, "vision cov_pose", robust, threshold)
    L = None if error_state is None else _error_state_matrix(error_state[1])

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        e, J = vision_pose_residual(values.atPose3(this.keys()[0]), T_CtoB, R_NR, T_meas)
        if jacobians is not None:
            jacobians[0] = J
        if L is None:
            return e
        if jacobians is not None:
            jacobians[1] = L
        return e + L @ values.atVector(this.keys()[1])

    keys = [x_key] if error_state is None else [x_key, error_state[0]]
    return gtsam.CustomFactor(model, keys, error)


def _error_state_matrix(L: ArrayLike) -> np.ndarray:
    L = np.array(L, dtype=float)
    if L.shape != (6, 6) or not np.all(np.isfinite(L)):
        raise ValueError(f"error_state matrix L must be a finite 6x6 matrix, got shape {L.shape}")
    return L


def vision_pose_prior_factor(
    x_key: int, R_BtoC: ArrayLike, p_CinB_m: ArrayLike, R_NtoR: ArrayLike,
    R_CtoR_meas: ArrayLike, p_CinR_meas: ArrayLike, cov_pose_6x6: ArrayLike,
    *, robust: RobustKernel = RobustKernel.NONE, threshold: float = DEFAULT_HUBER_THRESHOLD,
) -> gtsam.NonlinearFactor:
    """The pose factor of :func:`vision_pose_factor` as GTSAM's C++ ``PriorFactorPose3`` on the
    body pose (same arguments; ~100x cheaper to linearise than the Python ``CustomFactor``).

    With ``M = T_CtoB`` and the body pose the fix implies ``X_meas = T_NtoR^-1 T_meas M^-1``::

        T_meas^-1 T_CtoR(X) = M^-1 (X_meas^-1 X) M
        e(X) = Log(M^-1 (X_meas^-1 X) M) = Ad(M^-1) Log(X_meas^-1 X) = Ad(M^-1) e_prior(X)

    exactly (Log commutes with conjugation), so with the covariance moved to the body tangent,
    ``P_B = Ad(M) P Ad(M)^T``, the Mahalanobis distance (hence the factor's error, its robust
    weight and its Gauss-Newton system) is the camera-tangent factor's. The unwhitened residual
    is ``e_prior = Ad(M) e`` (in the body tangent).

    Raises:
        ValueError: NaN measurement, non-rotation matrices, singular covariance.
    """
    R_NR, T_meas, M = _pose_inputs(R_BtoC, p_CinB_m, R_NtoR, R_CtoR_meas, p_CinR_meas)
    P = np.asarray(cov_pose_6x6, dtype=float)
    _robust_noise(P, "vision cov_pose", robust, threshold)  # validates the camera covariance
    Ad = M.AdjointMap()
    P_B = Ad @ P @ Ad.T
    P_B = 0.5 * (P_B + P_B.T)
    model = _robust_noise(P_B, "vision cov_pose", robust, threshold)
    X_meas = gtsam.Pose3(gtsam.Rot3(R_NR.T), np.zeros(3)).compose(T_meas).compose(M.inverse())
    return gtsam.PriorFactorPose3(x_key, X_meas, model)


def key_features_factor(
    x_key: int, K_3x3: ArrayLike, R_BtoC: ArrayLike, p_CinB_m: ArrayLike, R_NtoR: ArrayLike,
    key_points_inR: ArrayLike, uv_key_px: ArrayLike, cov_key_6x6: ArrayLike,
    *, robust: RobustKernel = RobustKernel.NONE, threshold: float = DEFAULT_HUBER_THRESHOLD,
    error_state: tuple[int, ArrayLike] | None = None,
) -> gtsam.NonlinearFactor:
    """Reprojection of the three key features on body pose ``x_key`` (see module docstring).

    With ``error_state = (w_key, L)`` the residual is ``h(X) - z + L w`` (module docstring,
    "Detector-error state") and ``cov_key_6x6`` is its white part.

    Args:
        K_3x3: pinhole intrinsics (last row (0, 0, 1)), px.
        key_points_inR: (2, 3) left and right runway corners in R, m
            (``Marker.key_points_inR_m()``).
        uv_key_px: (3, 2) measured features, undistorted px (``VisionFix.uv_key_px``).
        cov_key_6x6: covariance of ``uv_key_px.ravel()``, px^2 (``VisionFix.cov_key``).

    Raises:
        ValueError: NaN measurement, bad K / rotations / shapes, singular covariance.
    """
    K = np.array(K_3x3, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError("K_3x3 must be a finite 3x3 pinhole matrix with last row (0, 0, 1)")
    R_BC = rotation(R_BtoC, "R_BtoC")
    R_NR = rotation(R_NtoR, "R_NtoR")
    p_CinB = vector(p_CinB_m, 3, "p_CinB_m")
    pts = vector(key_points_inR, 6, "key_points_inR").reshape(2, 3)
    z = measurement(uv_key_px, 6, "uv_key_px")
    model = _robust_noise(cov_key_6x6, "vision cov_key", robust, threshold)
    L = None if error_state is None else _error_state_matrix(error_state[1])

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        R, p = pose_parts(values.atPose3(this.keys()[0]))
        try:
            h, J = key_features_model(K, R, p, R_BC, p_CinB, R_NR, pts)
        except PointBehindCameraError:
            if jacobians is not None:
                jacobians[0] = np.zeros((6, 6))
                if L is not None:
                    jacobians[1] = np.zeros((6, 6))
            return np.full(6, BEHIND_CAMERA_RESIDUAL_PX)
        if jacobians is not None:
            jacobians[0] = J
        if L is None:
            return h - z
        if jacobians is not None:
            jacobians[1] = L
        return h - z + L @ values.atVector(this.keys()[1])

    keys = [x_key] if error_state is None else [x_key, error_state[0]]
    return gtsam.CustomFactor(model, keys, error)
