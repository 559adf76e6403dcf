"""Barometric altitude factor with a bias state.

Measurement equation (``datasets/sensors/baro.py`` is the forward model)::

    z = h_AMSL(p_meas; QNH_ref, dT_ref) - elevation_AMSL = -p_D + b + n      (m)

``z`` is the barometric altitude above the N origin, converted by
:func:`baro_altitude_above_origin_m` with the *reference* QNH and ISA temperature offset the
consumer was given (the MCAP metadata ``baro_qnh_reference_hpa`` and
``baro_temperature_offset_k``); ``b`` (state ``Z``, Vector of size 1, m) absorbs the QNH error,
the temperature error and the sensor drift. Residual ``h(x) - z`` with ``h = -p_D + b``::

    dh/dX = [0, 0, 0, -(R_BtoN^T e_D)^T],   dh/dZ = 1

(the barometer is taken at the IMU centre: its lever arm, centimetres, is below the ISA model's
accuracy).
"""
from __future__ import annotations

import math

import gtsam
import numpy as np

from datasets import atmosphere
from fusion.factors._common import as_noise, pose_parts

__all__ = ["baro_altitude_above_origin_m", "baro_model", "baro_factor",
           "BARO_CONSISTENCY_WINDOW", "BARO_CONSISTENCY_TAIL", "BARO_READMIT_TAIL",
           "BARO_TEST_HOLD_S"]

_E_D = np.array([0.0, 0.0, 1.0])

#: the barometer's consistency test (``fusion.factors.ils.IlsBeamMonitor`` keyed ``"baro"``,
#: without its stuck-value check): a drift faster than the bias random walk
#: (``baro_bias_rw_m``) is partly followed by the bias and the height, each innovation stays
#: inside the gate but they keep one sign (0.5 m/s: whitened innovations +2..+4 for seconds).
#: The windowed NIS sum and the signed mean shift over the last ``window`` attempts (20 at
#: 25 Hz: 0.8 s) reject the baro (``inconsistent``) as they reject an ILS beam. Only attempts
#: inside the gate are tested while the baro is admitted: a gross error (a step) stays the
#: gate's and the integrity monitor's to attribute and exclude (``fusion.integrity``). The null
#: is white (the simulator's barometer) unless ``baro_correlated_sigma_m`` /
#: ``baro_correlation_time_s`` give the sensor's Gauss-Markov error (an autopilot's barometer:
#: ``runwaynav.commands.replay.AUTOPILOT_BARO_ERROR``; docs/fusion.md "Barometer consistency")
BARO_CONSISTENCY_WINDOW = 20
#: ... declared inconsistent above the chi-square(window) quantile of this tail
BARO_CONSISTENCY_TAIL = 1e-3
#: ... readmitted once a whole window since then sums below the quantile of this tail
BARO_READMIT_TAIL = 0.05
#: the test assumes the estimate right: within this many seconds of a GNSS position or velocity
#: attempt beyond its gate, and with no vision fix fused in as long (vision fusing well makes
#: the rejected aid the suspect, as in the consequence check's veto), the estimate is the
#: suspect, and the baro attempts are not fed to the test (only gated; a baro already
#: inconsistent stays rejected). Without it a landing's IMU error on a real log (dronekit
#: log171, no vision, 228 s: GNSS and baro both ~5 m off the estimate) was blamed on the
#: barometer, which then stayed out while the GNSS was gated for the last 14 s
BARO_TEST_HOLD_S = 1.0


def baro_altitude_above_origin_m(
    pressure_pa: float, qnh_hpa: float, dT_k: float, elevation_amsl_m: float
) -> float:
    """Barometric altitude above the N origin, m: ISA altitude of ``pressure_pa`` with sea-level
    pressure ``qnh_hpa`` (hPa) and temperature offset ``dT_k`` (K), minus the origin's AMSL
    elevation ``elevation_amsl_m`` (m).

    Raises:
        ValueError: non-finite or non-positive pressure / QNH, or non-finite dT / elevation.
    """
    for name, value in (("pressure_pa", pressure_pa), ("qnh_hpa", qnh_hpa)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be finite and positive, got {value}")
    for name, value in (("dT_k", dT_k), ("elevation_amsl_m", elevation_amsl_m)):
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
    alt = float(atmosphere.altitude_m(pressure_pa, qnh_hpa * 100.0, dT_k))
    return alt - float(elevation_amsl_m)


def baro_model(
    R_BtoN: np.ndarray, p_BinN_m: np.ndarray, b_baro_m: float
) -> tuple[float, np.ndarray, np.ndarray]:
    """``(h_m, J_h_X (1, 6), J_h_Z (1, 1))`` of ``h = -p_D + b``."""
    h = -float(p_BinN_m[2]) + float(b_baro_m)
    J_X = np.zeros((1, 6))
    J_X[0, 3:] = -R_BtoN[2]  # -(R^T e_D)^T: the down row of R_BtoN
    return h, J_X, np.ones((1, 1))


def baro_factor(
    x_key: int, z_key: int, altitude_above_origin_m: float, noise
) -> gtsam.NonlinearFactor:
    """Barometric altitude above the N origin (m) on pose ``x_key`` and bias ``z_key``;
    ``noise``: a 1-D gtsam noise model or a sigma in m.

    Raises:
        ValueError: a NaN/Inf altitude or a bad noise.
    """
    z = float(altitude_above_origin_m)
    if not math.isfinite(z):
        raise ValueError(f"measurement altitude_above_origin_m is not finite: {z}")

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        R, p = pose_parts(values.atPose3(this.keys()[0]))
        b = values.atVector(this.keys()[1])
        h, J_X, J_Z = baro_model(R, p, float(b[0]))
        if jacobians is not None:
            jacobians[0] = J_X
            jacobians[1] = J_Z
        return np.array([h - z])

    return gtsam.CustomFactor(as_noise(noise, 1, "baro"), [x_key, z_key], error)
