"""GNSS antenna position and velocity factors (lever arm ``p_AinB_m`` from the IMU centre).

Measurement equations (``datasets/sensors/gnss.py`` is the forward model they invert)::

    z_p = p_BinN + R_BtoN p_AinB + n_p                          (m, in N)
    z_v = v_BinN + R_BtoN (omega_BinB x p_AinB) + n_v            (m/s, in N)

Residuals are ``h(x) - z``. Jacobians with respect to the Pose3 tangent ``[dtheta, dt]`` (right
perturbation) and the velocity::

    dh_p/dX = [-R skew(p_AinB), R]
    dh_v/dX = [-R skew(omega x p_AinB), 0],   dh_v/dV = I

The fix must be converted to N by ``Runway.frame.geodetic_to_ned`` first (the only WGS84 code);
it is attached at its capture time ``t_ns`` (the receiver's epoch), not at its arrival.
The position factor is GTSAM's ``GPSFactorArm`` (same equation, C++); the velocity factor a
``gtsam.CustomFactor``.

:class:`GnssReceiverMonitor` is the receiver's consistency test beyond the single-fix gate (a
spoofer's coherent pull-off, ``FusionOptions.gnss_mean_shift_limit``).
"""
from __future__ import annotations

import math

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from fusion.factors._common import as_noise, measurement, pose_parts, skew, vector
from fusion.factors.ils import MEAN_SHIFT_LIMIT, IlsBeamMonitor

_I3 = np.eye(3)
_I3.flags.writeable = False

__all__ = ["gnss_position_model", "gnss_velocity_model", "gnss_position_factor",
           "gnss_velocity_factor", "GnssReceiverMonitor"]

#: the channels of :class:`GnssReceiverMonitor`: the N/E/D axes of the velocity innovation
GNSS_VELOCITY_AXES = ("gnss_velocity_north", "gnss_velocity_east", "gnss_velocity_down")
#: ... and the tails of its windowed NIS test (declared inconsistent, readmitted): the ILS beams'
#: defaults (``FusionOptions.ils_consistency_tail``, ``ils_readmit_tail``)
GNSS_CONSISTENCY_TAIL, GNSS_READMIT_TAIL = 1e-3, 0.05


def gnss_position_model(
    R_BtoN: np.ndarray, p_BinN_m: np.ndarray, p_AinB_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(p_AinN_m, J_pA_X)``: predicted antenna position in N and its (3, 6) Jacobian."""
    h = p_BinN_m + R_BtoN @ p_AinB_m
    J = np.empty((3, 6))
    J[:, :3] = -R_BtoN @ skew(p_AinB_m)
    J[:, 3:] = R_BtoN
    return h, J


def gnss_velocity_model(
    R_BtoN: np.ndarray, v_BinN_mps: np.ndarray, omega_BinB_radps: np.ndarray,
    p_AinB_m: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(v_AinN_mps, J_vA_X (3, 6), J_vA_V (3, 3))``: predicted antenna velocity in N."""
    arm_B = skew(omega_BinB_radps) @ p_AinB_m  # omega x p_AinB (np.cross is slow)
    h = v_BinN_mps + R_BtoN @ arm_B
    J_X = np.zeros((3, 6))
    J_X[:, :3] = -R_BtoN @ skew(arm_B)
    return h, J_X, _I3


def gnss_position_factor(
    x_key: int, p_AinN_m: ArrayLike, p_AinB_m: ArrayLike, noise
) -> gtsam.NonlinearFactor:
    """Antenna position fix ``p_AinN_m`` (m, N) on pose ``x_key``; ``noise``: a gtsam noise
    model of dimension 3 or sigmas / covariance in m (see :func:`fusion.noise.noise_model`).

    Raises:
        ValueError: NaN/Inf measurement or lever arm, or a bad noise.
    """
    z = measurement(p_AinN_m, 3, "p_AinN_m")
    lever = vector(p_AinB_m, 3, "p_AinB_m")
    return gtsam.GPSFactorArm(x_key, z, lever, as_noise(noise, 3, "GNSS position"))


def gnss_velocity_factor(
    x_key: int, v_key: int, v_AinN_mps: ArrayLike, omega_BinB_radps: ArrayLike,
    p_AinB_m: ArrayLike, noise,
) -> gtsam.NonlinearFactor:
    """Antenna velocity ``v_AinN_mps`` (m/s, N) on pose ``x_key`` and velocity ``v_key``, with
    the body rate ``omega_BinB_radps`` (rad/s, bias-corrected gyro) at the fix time.

    Raises:
        ValueError: NaN/Inf measurement, rate or lever arm, or a bad noise.
    """
    z = measurement(v_AinN_mps, 3, "v_AinN_mps")
    omega = vector(omega_BinB_radps, 3, "omega_BinB_radps")
    lever = vector(p_AinB_m, 3, "p_AinB_m")

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        R, _ = pose_parts(values.atPose3(this.keys()[0]))
        v = values.atVector(this.keys()[1])
        h, J_X, J_V = gnss_velocity_model(R, v, omega, lever)
        if jacobians is not None:
            jacobians[0] = J_X
            jacobians[1] = J_V
        return h - z

    return gtsam.CustomFactor(as_noise(noise, 3, "GNSS velocity"), [x_key, v_key], error)


class GnssReceiverMonitor:
    """The GNSS receiver's consistency test on its velocity innovations (per N/E/D axis).

    A spoofer's coherent pull-off (offset ``a t^2 / 2``, velocity ``a t``: position and velocity
    agree with each other, so no test of the receiver against itself sees it) is absorbed by the
    slow GNSS error state ``G`` and passes the 5-sigma gate for seconds while it drags the
    velocity; the velocity innovations against an estimate held by vision and the IMU keep their
    sign meanwhile. Each velocity attempt (fused, gated or rejected by this test: its innovation
    is computed) gives per axis ``z = nu_k / sqrt(S_kk)``; the ILS beams' monitor
    (:class:`fusion.factors.ils.IlsBeamMonitor`: signed mean shift over 5, 10, 20 attempts and
    the windowed NIS) tests ``z * MEAN_SHIFT_LIMIT / limit``, i.e. ``|sum of the last m z| /
    sqrt(m)`` against ``limit`` white-noise sigmas, and the windowed sum of those scaled ``z^2``
    against chi-square(window): both statistics as if the receiver's innovation variance were
    ``(limit / 4.5)^2`` times the ``S`` it reports (4.9 for the default 10). Real receivers'
    innovations are correlated (log171: lag-1 autocorrelation 0.74-0.86 at 5 Hz), so ``limit``
    is calibrated on real logs, not the white 4.5.

    Any axis inconsistent declares the receiver inconsistent (its position and velocity come
    from one solution: both are rejected) until every axis has had a consistent readmission
    window. Each state change is returned as words for the filter's event.
    """

    def __init__(self, limit: float, window: int) -> None:
        self.limit = float(limit)
        self.scale = MEAN_SHIFT_LIMIT / self.limit if self.limit > 0 else 0.0
        self._mon = IlsBeamMonitor(0, 0.0, int(window) if self.limit > 0 else 0,
                                   GNSS_CONSISTENCY_TAIL, GNSS_READMIT_TAIL,
                                   shift_cause="a pull-off")

    @property
    def enabled(self) -> bool:
        return self._mon.window > 0

    @property
    def inconsistent(self) -> frozenset[str]:
        """The velocity axes declared inconsistent now (empty: the receiver is consistent)."""
        return frozenset(self._mon.inconsistent)

    def reset(self) -> None:
        """Forget the innovations and the verdict (they were against a state that was dropped,
        or nothing independent of the receiver holds the estimate any more)."""
        self._mon.reset()

    def velocity(self, innovation: np.ndarray,
                 innovation_cov: np.ndarray) -> tuple[bool, list[str]]:
        """(the receiver is inconsistent, the state changes' words) after one velocity attempt
        with innovation ``nu`` (m/s, N) and its covariance ``S``."""
        if not self.enabled:
            return False, []
        nu = np.asarray(innovation, float).reshape(-1)
        S = np.asarray(innovation_cov, float)
        before = bool(self._mon.inconsistent)
        words = []
        for k, axis in enumerate(GNSS_VELOCITY_AXES):
            s_kk = float(S[k, k]) if nu.shape == (3,) and S.shape == (3, 3) else math.nan
            z = float(nu[k]) / math.sqrt(s_kk) * self.scale if s_kk > 0 else math.nan
            ok = math.isfinite(z)
            _, change = self._mon.consistency(axis, z * z if ok else math.nan, z if ok else None)
            if change:
                words.append(f"{change} [innovations scaled by {self.scale:.3g}: the limit is "
                             f"{self.limit:g} white-noise sigmas]")
        now = bool(self._mon.inconsistent)
        if now and not before:
            axes = ", ".join(sorted(self._mon.inconsistent))
            words.append(f"GNSS receiver inconsistent ({axes}): position and velocity rejected "
                         "until a window is consistent")
        elif before and not now:
            words.append("GNSS receiver consistent again: position and velocity readmitted")
        return now, words
