"""Measurements between nodes without a node of their own: the state at the capture time
predicted from an anchor node with the raw IMU (no clamping to the nearest node).

High-rate scalar sensors (baro 25 Hz, ILS 10 Hz) would otherwise add 35 nodes per second to
the window and make every fixed-lag update several times slower. Their factor is written on the
anchor node ``a`` (the grid node at or before the capture time ``t_m``, so the anchor is the same
whatever the arrival order) through the preintegrated IMU increment
``(dR, dp) = (Delta R_am, Delta p_am)`` over ``[t_a, t_m)`` (GTSAM preintegration at the bias
estimate ``b_hat`` of the anchor)::

    tau = t_m - t_a
    R_m = R_a dR
    p_m = p_a + v_a tau + g tau^2 / 2 + R_a (dp - tau^2 / 2 (b_acc - b_hat_acc))

and the sensor's measurement model ``h(R_m, p_m, ...)`` (``fusion.factors``) is evaluated there.
Models that also need the velocity at ``t_m`` (GNSS velocity; :data:`NavModel`) get

    v_m = v_a + g tau + R_a (dv - tau (b_acc - b_hat_acc))         dv = Delta v_am
Jacobians of the predicted pose (right perturbation ``[dtheta, dt]`` of both poses, with
``d = dp - tau^2 / 2 (b_acc - b_hat_acc)``)::

    dtheta_m = dR^T dtheta_a
    dt_m     = dR^T (dt_a - skew(d) dtheta_a) + tau R_m^T dv_a - tau^2 / 2 dR^T db_acc

and, with ``u = dv - tau (b_acc - b_hat_acc)``::

    dv_m = dv_a - R_a skew(u) dtheta_a - tau R_a db_acc

The gyro-bias sensitivity of ``dR`` (about ``tau * db_gyro``) and the IMU noise over ``tau``
(at most one node spacing, 0.2 s by default: micrometres for the grades in
``datasets.sensors.imu``) are neglected.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from datasets.frames import F64, skew

#: ``model(R_BtoN, p_BinN_m, b_baro_m) -> (h (k,), J_h_X (k, 6), J_h_Z (k, 1) | None)``
PoseModel = Callable[[F64, F64, float], tuple[F64, F64, F64 | None]]
#: ``model(R_BtoN, p_BinN_m, v_BinN_mps, s) -> (h (k,), J_h_X (k, 6), J_h_V (k, 3) | None,
#: J_h_S (k, m) | None)`` with ``s`` the value of an additive sensor-error state (or ``None``)
NavModel = Callable[[F64, F64, F64, "F64 | None"], tuple[F64, F64, "F64 | None", "F64 | None"]]

_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


@dataclass(frozen=True)
class ImuOffset:
    """The IMU increment from an anchor node to a capture time (see module docstring).

    Attributes:
        dR: ``Delta R_am`` (3, 3).
        dp_m: ``Delta p_am`` in the anchor's body frame, m.
        tau_s: ``t_m - t_a``, s.
        g_inN_mps2: gravity in N, m/s^2.
        b_acc_hat_mps2: accelerometer bias the increment was integrated with.
        dv_mps: ``Delta v_am`` in the anchor's body frame, m/s.
    """

    dR: F64
    dp_m: F64
    tau_s: float
    g_inN_mps2: F64
    b_acc_hat_mps2: F64
    dv_mps: F64 = field(default_factory=lambda: _ZERO3)

    @classmethod
    def from_pim(cls, pim: gtsam.PreintegratedImuMeasurements | gtsam.PreintegratedCombinedMeasurements,
                 g_inN_mps2: F64) -> "ImuOffset":
        return cls(pim.deltaRij().matrix(), np.asarray(pim.deltaPij(), float), float(pim.deltaTij()),
                   np.asarray(g_inN_mps2, float), np.asarray(pim.biasHat().accelerometer(), float),
                   np.asarray(pim.deltaVij(), float))

    def predict(self, R_a: F64, p_a: F64, v_a: F64, b_acc: F64) -> tuple[F64, F64, F64, F64, F64]:
        """``(R_m, p_m, J_Xm_Xa (6, 6), J_Xm_Va (6, 3), J_Xm_Ba (6, 6))``."""
        tau = self.tau_s
        d = self.dp_m - 0.5 * tau * tau * (np.asarray(b_acc) - self.b_acc_hat_mps2)
        R_m = R_a @ self.dR
        p_m = p_a + v_a * tau + 0.5 * self.g_inN_mps2 * tau * tau + R_a @ d
        dRt = self.dR.T
        J_X = np.zeros((6, 6))
        J_X[:3, :3] = dRt
        J_X[3:, :3] = -dRt @ skew(d)
        J_X[3:, 3:] = dRt
        J_V = np.zeros((6, 3))
        J_V[3:, :] = tau * R_m.T
        J_B = np.zeros((6, 6))
        J_B[3:, :3] = -0.5 * tau * tau * dRt
        return R_m, p_m, J_X, J_V, J_B


def predicted_model(offset: ImuOffset, model: PoseModel, R_a: F64, p_a: F64, v_a: F64,
                    b_acc: F64, zb: float) -> tuple[F64, dict[str, F64]]:
    """``(h, {"x": J, "v": J, "b": J[, "z": J]})`` of ``model`` at the predicted pose.

    The chain rule with the block structure of :meth:`ImuOffset.predict` written out (this runs
    in every relinearisation of a ``gtsam.CustomFactor``): with ``A = J_h,t dR^T``,
    ``J_x = [J_h,theta dR^T - A skew(d), A]``, ``J_v = tau J_h,t R_m^T``,
    ``J_b = [-tau^2 / 2 A, 0]``.
    """
    tau = offset.tau_s
    d = offset.dp_m - (0.5 * tau * tau) * (np.asarray(b_acc) - offset.b_acc_hat_mps2)
    R_m = R_a @ offset.dR
    p_m = p_a + v_a * tau + (0.5 * tau * tau) * offset.g_inN_mps2 + R_a @ d
    h, J_h, J_z = model(R_m, p_m, zb)
    jx, jv, jb = _pose_chain(offset, J_h, d, R_m)
    jac = {"x": jx, "v": jv, "b": jb}
    if J_z is not None:
        jac["z"] = J_z
    return np.atleast_1d(np.asarray(h, float)), jac


def _pose_chain(offset: ImuOffset, J_h: F64, d: F64, R_m: F64) -> tuple[F64, F64, F64]:
    """``(J_x, J_v, J_b)`` of a model's pose Jacobian ``J_h`` (k x 6, [theta, p]) through the IMU
    increment: ``A = J_h,t dR^T``, ``J_x = [J_h,theta dR^T - A skew(d), A]``,
    ``J_v = tau J_h,t R_m^T``, ``J_b = [-tau^2 / 2 A, 0]``."""
    tau = offset.tau_s
    dRt = offset.dR.T
    A = J_h[:, 3:] @ dRt
    k = J_h.shape[0]
    jx = np.empty((k, 6))
    jx[:, :3] = J_h[:, :3] @ dRt - A @ skew(d)
    jx[:, 3:] = A
    jb = np.zeros((k, 6))
    jb[:, :3] = (-0.5 * tau * tau) * A
    return jx, tau * (J_h[:, 3:] @ R_m.T), jb


def predicted_nav_model(offset: ImuOffset, model: NavModel, R_a: F64, p_a: F64, v_a: F64,
                        b_acc: F64, s: F64 | None) -> tuple[F64, dict[str, F64]]:
    """``(h, {"x": J, "v": J, "b": J[, "s": J]})`` of a :data:`NavModel` (pose and velocity
    at the capture time) through the IMU increment (module docstring): the pose part of the chain
    rule is :func:`predicted_model`'s; the velocity part adds
    ``J_x,theta -= J_h,v R_a skew(u)``, ``J_v += J_h,v``, ``J_b,acc -= tau J_h,v R_a``."""
    tau = offset.tau_s
    db = np.asarray(b_acc, float) - offset.b_acc_hat_mps2
    d = offset.dp_m - (0.5 * tau * tau) * db
    u = offset.dv_mps - tau * db
    R_m = R_a @ offset.dR
    p_m = p_a + v_a * tau + (0.5 * tau * tau) * offset.g_inN_mps2 + R_a @ d
    v_m = v_a + tau * offset.g_inN_mps2 + R_a @ u
    h, J_h, J_hv, J_s = model(R_m, p_m, v_m, s)
    jx, jv, jb = _pose_chain(offset, J_h, d, R_m)
    if J_hv is not None:
        B = J_hv @ R_a
        jx[:, :3] -= B @ skew(u)
        jv = jv + J_hv
        jb[:, :3] -= tau * B
    jac = {"x": jx, "v": jv, "b": jb}
    if J_s is not None:
        jac["s"] = J_s
    return np.atleast_1d(np.asarray(h, float)), jac


def _anchor_factor(x_key: int, v_key: int, b_key: int, s_key: int | None, offset: ImuOffset,
                   model: PoseModel | NavModel, z: F64, noise: gtsam.noiseModel.Base,
                   nav: bool) -> gtsam.NonlinearFactor:
    """``h - z`` of one predicted measurement as a ``gtsam.CustomFactor`` on the anchor's keys
    ``X_a, V_a, B_a`` and the optional additive state ``s_key``: a :data:`PoseModel` through
    :func:`predicted_model` (``s`` the scalar bias) or, with ``nav``, a :data:`NavModel`
    through :func:`predicted_nav_model` (``s`` a vector)."""
    z = np.atleast_1d(np.asarray(z, float))
    keys = [x_key, v_key, b_key] + ([s_key] if s_key is not None else [])
    evaluate = predicted_nav_model if nav else predicted_model
    s_jac = "s" if nav else "z"

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(keys[0])
        if s_key is None:
            s = None if nav else 0.0
        else:
            s = values.atVector(keys[3])
            s = s if nav else float(s[0])
        h, jac = evaluate(offset, model, pose.rotation().matrix(), np.asarray(pose.translation()),
                          values.atVector(keys[1]), values.atConstantBias(keys[2]).accelerometer(), s)
        if jacobians is not None:
            jacobians[0] = jac["x"]
            jacobians[1] = jac["v"]
            jacobians[2] = jac["b"]
            if s_key is not None:
                jacobians[3] = jac[s_jac]
        return h - z

    return gtsam.CustomFactor(noise, keys, error)


def predicted_nav_factor(x_key: int, v_key: int, b_key: int, s_key: int | None, offset: ImuOffset,
                         model: NavModel, z: F64, noise: gtsam.noiseModel.Base) -> gtsam.NonlinearFactor:
    """``h(X_m, V_m(X_a, V_a, B_a)[, S_a]) - z`` (:func:`predicted_nav_model`) as a
    ``gtsam.CustomFactor`` on the anchor's keys; ``s_key`` an additive sensor-error state."""
    return _anchor_factor(x_key, v_key, b_key, s_key, offset, model, z, noise, nav=True)


def predicted_factor(x_key: int, v_key: int, b_key: int, z_key: int | None, offset: ImuOffset,
                     model: PoseModel, z: F64, noise: gtsam.noiseModel.Base) -> gtsam.NonlinearFactor:
    """``h(X_m(X_a, V_a, B_a)[, Z_a]) - z`` as a ``gtsam.CustomFactor`` on the anchor's keys."""
    return _anchor_factor(x_key, v_key, b_key, z_key, offset, model, z, noise, nav=False)


@dataclass(frozen=True, eq=False)
class PredictedTerm:
    """One scalar predicted measurement ``h(X_m(X_a, V_a, B_a)[, K]) - z`` on an anchor, before
    it becomes a factor: :meth:`factor` (alone) or :func:`predicted_group_factor` (stacked with
    the other terms of the same anchor in one smoother update).

    With ``nav`` the model is a :data:`NavModel` (vector measurements: GNSS, vision; never
    stacked) and ``z_key`` its additive sensor-error state.

    ``lin`` is the term's linearisation where the filter gated it, at the anchor's current
    estimate (the Jacobians the gate computed anyway): ``(e, (J_X, J_V, J_B[, J_K]))`` with
    ``e = h - z`` (k,) and one Jacobian per key of ``x_key, v_key, b_key[, z_key]``. The smoother
    uses it (:func:`stacked_linearization`) to freeze the term at that same estimate
    (``FusionOptions.linearize_once``) without evaluating the model again; ``None``: not
    available, the factor is linearised by GTSAM."""

    x_key: int
    v_key: int
    b_key: int
    z_key: int | None
    offset: ImuOffset
    model: PoseModel
    z: F64
    noise: gtsam.noiseModel.Base
    nav: bool = False
    lin: tuple[F64, tuple[F64, ...]] | None = None

    @property
    def keys(self) -> list[int]:
        return [self.x_key, self.v_key, self.b_key] + ([self.z_key] if self.z_key is not None else [])

    @property
    def stackable(self) -> bool:
        """One row, plain Gaussian noise (no robust kernel): stacking is then exact."""
        n = self.noise
        return not self.nav and n.dim() == 1 and not isinstance(n, gtsam.noiseModel.Robust)

    def factor(self) -> gtsam.NonlinearFactor:
        return _anchor_factor(self.x_key, self.v_key, self.b_key, self.z_key, self.offset,
                              self.model, self.z, self.noise, self.nav)


def stacked_linearization(terms: list[PredictedTerm]) -> tuple[list[int], list[F64], F64, gtsam.noiseModel.Base]:
    """``(keys, Jacobians per key, e, noise)`` of the terms' gate linearisations
    (:attr:`PredictedTerm.lin`, all present) stacked into one factor: one term alone keeps its
    own noise model; several (the :attr:`~PredictedTerm.stackable` terms of one anchor, as
    :func:`predicted_group_factor`) get ``Diagonal(sigma_1, ..., sigma_n)`` and the union of
    their keys (``x, v, b`` then the additive states in order of appearance), a key a term
    does not have contributing zero columns to its rows. The linear model of
    :func:`predicted_group_factor` at the same estimate, without evaluating a sensor model."""
    if any(t.lin is None for t in terms):
        raise ValueError("stacked_linearization: a term has no linearisation")
    if len(terms) == 1:
        t = terms[0]
        e, jac = np.asarray(t.lin[0], float).reshape(-1), [np.asarray(J, float) for J in t.lin[1]]
        if len(jac) != len(t.keys) or any(J.shape[0] != e.shape[0] for J in jac):
            raise ValueError(f"stacked_linearization: {len(jac)} Jacobians for {len(t.keys)} keys, "
                             f"rows {[J.shape[0] for J in jac]} for {e.shape[0]} residuals")
        return t.keys, jac, e, t.noise
    t0 = terms[0]
    base = [t0.x_key, t0.v_key, t0.b_key]
    keys = list(base)
    for t in terms:
        if [t.x_key, t.v_key, t.b_key] != base or not t.stackable:
            raise ValueError("stacked_linearization: terms of one anchor, scalar, not robust")
        if t.z_key is not None and t.z_key not in keys:
            keys.append(t.z_key)
    n = len(terms)
    lins = [t.lin for t in terms]
    jac = [np.concatenate([J[c] for _, J in lins]) for c in range(3)]  # (n, 6), (n, 3), (n, 6)
    if jac[0].shape != (n, 6) or jac[1].shape != (n, 3) or jac[2].shape != (n, 6):
        raise ValueError("stacked_linearization: a term's Jacobians are not one row each")
    e = np.concatenate([np.asarray(err, float).reshape(-1) for err, _ in lins])
    for extra in keys[3:]:
        J_k = np.zeros((n, 1))
        for r, t in enumerate(terms):
            if t.z_key == extra:
                J_k[r, 0] = t.lin[1][3][0, 0]
        jac.append(J_k)
    sigmas = np.array([float(t.noise.sigmas()[0]) for t in terms])
    return keys, jac, e, gtsam.noiseModel.Diagonal.Sigmas(sigmas)


def predicted_group_factor(terms: list[PredictedTerm]) -> gtsam.NonlinearFactor:
    """The scalar terms of one anchor (same ``x_key``, ``v_key``, ``b_key``, all
    :attr:`PredictedTerm.stackable`) as one ``gtsam.CustomFactor`` with the residuals stacked
    and the noise ``Diagonal(sigma_1, ..., sigma_n)``. Its error is the sum of the terms'
    errors and its Gauss-Newton system the sum of theirs (independent rows): exactly the
    graph of one factor per term, for one Python callback instead of n. The prediction and the
    chain rule of :func:`predicted_model` run vectorised over the terms; each term's sensor
    model (``fusion.factors``) is evaluated at its own predicted pose."""
    t0 = terms[0]
    base = [t0.x_key, t0.v_key, t0.b_key]
    extra: list[int] = []
    for t in terms:
        if (t.x_key, t.v_key, t.b_key) != tuple(base) or not t.stackable:
            raise ValueError("predicted_group_factor: terms of one anchor, scalar, not robust")
        if t.z_key is not None and t.z_key not in extra:
            extra.append(t.z_key)
    keys = base + extra
    col = [None if t.z_key is None else extra.index(t.z_key) for t in terms]
    n = len(terms)
    dR = np.stack([t.offset.dR for t in terms])                      # (n, 3, 3)
    dRt = dR.transpose(0, 2, 1)
    dp = np.stack([t.offset.dp_m for t in terms])                    # (n, 3)
    tau = np.array([t.offset.tau_s for t in terms])                  # (n,)
    half_t2 = (0.5 * tau * tau)[:, None]
    bhat = np.stack([t.offset.b_acc_hat_mps2 for t in terms])        # (n, 3)
    g_term = half_t2 * np.stack([t.offset.g_inN_mps2 for t in terms])
    z = np.array([float(t.z[0]) for t in terms])
    sigmas = np.array([float(t.noise.sigmas()[0]) for t in terms])
    models = [t.model for t in terms]
    noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(keys[0])
        R_a = pose.rotation().matrix()
        p_a = np.asarray(pose.translation())
        v_a = values.atVector(keys[1])
        b_acc = np.asarray(values.atConstantBias(keys[2]).accelerometer())
        zb = [float(values.atVector(k)[0]) for k in extra]
        d = dp - half_t2 * (b_acc - bhat)                            # (n, 3)
        R_m = R_a @ dR                                               # (n, 3, 3)
        p_m = p_a + tau[:, None] * v_a + g_term + d @ R_a.T           # (n, 3)
        h = np.empty(n)
        Jh = np.empty((n, 6))
        Jz = np.zeros(n)
        for k in range(n):
            c = col[k]
            hk, Jk, Jzk = models[k](R_m[k], p_m[k], 0.0 if c is None else zb[c])
            h[k] = float(np.asarray(hk).reshape(-1)[0])
            Jh[k] = Jk[0]
            if Jzk is not None:
                Jz[k] = Jzk[0, 0]
        if jacobians is not None:
            Jt = Jh[:, 3:]
            A = (Jt[:, None, :] @ dRt)[:, 0, :]                        # J_h,t dR^T
            jx = np.empty((n, 6))
            # row k of -(A skew(d)) is the cross product A_k x d_k (np.cross is slow)
            jx[:, :3] = (Jh[:, None, :3] @ dRt)[:, 0, :]
            jx[:, 0] -= A[:, 1] * d[:, 2] - A[:, 2] * d[:, 1]
            jx[:, 1] -= A[:, 2] * d[:, 0] - A[:, 0] * d[:, 2]
            jx[:, 2] -= A[:, 0] * d[:, 1] - A[:, 1] * d[:, 0]
            jx[:, 3:] = A
            jb = np.zeros((n, 6))
            jb[:, :3] = -half_t2 * A
            jacobians[0] = jx
            jacobians[1] = tau[:, None] * (R_m @ Jt[:, :, None])[:, :, 0]  # tau J_h,t R_m^T
            jacobians[2] = jb
            for j in range(len(extra)):
                J = np.zeros((n, 1))
                for k in range(n):
                    if col[k] == j:
                        J[k, 0] = Jz[k]
                jacobians[3 + j] = J
        return h - z

    return gtsam.CustomFactor(noise, keys, error)
