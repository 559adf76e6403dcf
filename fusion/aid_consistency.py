"""The barometer's and the GNSS receiver's consistency tests with the rules on when they run,
shared by the graph filter (:class:`fusion.filter.NavigationFilter`) and the EKF baseline
(:class:`fusion.ekf.EkfFilter`), so both filters handle the same faults the same way.

Each filter computes an attempt's innovation ``nu``, its covariance ``S``, ``NIS`` and gate
test ratio, then asks :meth:`AidConsistency.attempt` before its gate; an attempt rejected here
is counted ``inconsistent``. The filter reports what each attempt became
(:meth:`AidConsistency.gated`, :meth:`AidConsistency.fused`) and calls
:meth:`AidConsistency.reset` when it re-initialises (the innovations were against the state
being dropped). The tests (``docs/fusion.md``):

* **barometer** (``fusion.factors.baro``: :class:`fusion.factors.ils.IlsBeamMonitor` keyed
  ``"baro"``, windowed NIS and signed mean shift, the correlated-error null of
  ``baro_correlated_sigma_m`` / ``baro_correlation_time_s``): only attempts inside the gate are
  tested while the baro is admitted (a gross error is the gate's and the integrity monitor's);
  the test is held within :data:`~fusion.factors.baro.BARO_TEST_HOLD_S` of a GNSS attempt beyond
  its gate unless vision was fused in as long (the estimate is then the suspect); event
  ``baro_consistency``.
* **GNSS receiver** (:class:`fusion.factors.gnss.GnssReceiverMonitor`, ``gnss_mean_shift_limit``,
  ``gnss_consistency_window``): every velocity attempt is tested, position and velocity are
  rejected together; it runs only while vision or ILS (:data:`GNSS_REFERENCES`) was fused within
  ``reference_window_ns`` (the graph's and the EKF's ``lag_s``), else a rejected receiver is
  readmitted; event ``gnss_consistency``.
"""
from __future__ import annotations

import math

import numpy as np

from fusion.factors.baro import (
    BARO_CONSISTENCY_TAIL, BARO_CONSISTENCY_WINDOW, BARO_READMIT_TAIL, BARO_TEST_HOLD_S,
)
from fusion.factors.gnss import GnssReceiverMonitor
from fusion.factors.ils import IlsBeamMonitor
from fusion.options import FusionOptions
from fusion.outputs import Sensor

__all__ = ["AidConsistency", "CONSISTENCY_SENSORS", "GNSS_REFERENCES"]

#: the aids :meth:`AidConsistency.attempt` tests
CONSISTENCY_SENSORS = frozenset({Sensor.BARO, Sensor.GNSS, Sensor.GNSS_VELOCITY})
#: aids independent of the GNSS receiver and the IMU that the GNSS consistency test needs fused
#: within the reference window
GNSS_REFERENCES = frozenset({Sensor.VISION, Sensor.LOCALIZER, Sensor.GLIDESLOPE})
_GNSS = (Sensor.GNSS, Sensor.GNSS_VELOCITY)


class AidConsistency:
    """The baro and GNSS consistency tests of one filter (module docstring).

    Args:
        options: the filter's :class:`fusion.options.FusionOptions` (``baro_correlated_*``,
            ``gnss_mean_shift_limit``, ``gnss_consistency_window``).
        reference_window_s: the GNSS test runs while vision or ILS was fused at most this many
            seconds before the attempt's capture time.
    """

    def __init__(self, options: FusionOptions, reference_window_s: float) -> None:
        self.baro = IlsBeamMonitor(0, 0.0, BARO_CONSISTENCY_WINDOW, BARO_CONSISTENCY_TAIL,
                                   BARO_READMIT_TAIL, shift_cause="a drift",
                                   correlated_sigma=options.baro_correlated_sigma_m,
                                   correlation_s=options.baro_correlation_time_s)
        self.gnss = GnssReceiverMonitor(options.gnss_mean_shift_limit,
                                        options.gnss_consistency_window)
        self.reference_window_s = float(reference_window_s)
        self._reference_window_ns = int(round(self.reference_window_s * 1e9))
        self.reset()

    def reset(self) -> None:
        """Forget the innovations, the verdicts and the aids' times (re-initialisation)."""
        self.baro.reset()
        self.gnss.reset()
        self._gnss_gated_ns: int | None = None  # the newest GNSS attempt beyond its gate
        self._vision_fused_ns: int | None = None  # the newest vision fix fused
        self._gnss_reference_ns: int | None = None  # the newest GNSS_REFERENCES aid fused

    @property
    def gnss_rejected_axes(self) -> frozenset[str]:
        """The velocity axes for which the GNSS test rejects the receiver now (empty: not)."""
        return self.gnss.inconsistent

    def attempt(self, sensor: Sensor, t_ns: int, nu: np.ndarray, S: np.ndarray, nis: float,
                ratio: float) -> tuple[bool, list[tuple[str, str]]]:
        """(the attempt is rejected as ``inconsistent``, the events ``(kind, words)`` its tests
        raised) for one attempt of ``sensor`` captured at ``t_ns`` with innovation ``nu``, its
        covariance ``S``, ``nis`` and gate test ratio ``ratio`` (> 1: beyond the gate). Other
        sensors than :data:`CONSISTENCY_SENSORS`: ``(False, [])``."""
        if sensor is Sensor.BARO:
            return self._baro(t_ns, nu, S, nis, ratio)
        if sensor in _GNSS:
            return self._gnss(sensor, t_ns, nu, S)
        return False, []

    @staticmethod
    def detail(sensor: Sensor, nis: float) -> str:
        """The ``AidStatus.detail`` of an attempt :meth:`attempt` rejects."""
        if sensor is Sensor.BARO:
            return f"NIS {nis:.3g}"
        return f"NIS {nis:.3g}; the GNSS consistency test rejects the receiver"

    def gated(self, sensor: Sensor, t_ns: int) -> None:
        """An attempt captured at ``t_ns`` was refused by the gate (a GNSS one holds the baro
        test)."""
        if sensor in _GNSS:
            self._gnss_gated_ns = max(t_ns, self._gnss_gated_ns or t_ns)

    def fused(self, sensor: Sensor, t_ns: int) -> None:
        """An attempt captured at ``t_ns`` was fused (vision: the baro test is not held; vision
        or ILS: the GNSS test has its reference)."""
        if sensor is Sensor.VISION:
            self._vision_fused_ns = max(t_ns, self._vision_fused_ns or t_ns)
        if sensor in GNSS_REFERENCES:
            self._gnss_reference_ns = max(t_ns, self._gnss_reference_ns or t_ns)

    def _baro(self, t_ns: int, nu: np.ndarray, S: np.ndarray, nis: float,
              ratio: float) -> tuple[bool, list[tuple[str, str]]]:
        hold_ns = BARO_TEST_HOLD_S * 1e9
        vision_ns = self._vision_fused_ns
        held = (self._gnss_gated_ns is not None and t_ns - self._gnss_gated_ns < hold_ns
                and (vision_ns is None or t_ns - vision_ns >= hold_ns))
        rejected = "baro" in self.baro.inconsistent
        events = []
        # held: the estimate is the suspect; beyond the gate while admitted: a gross error,
        # the gate's and the integrity monitor's (its exclusion), not this test's
        if not held and (rejected or (math.isfinite(ratio) and ratio <= 1.0)):
            z = float(nu[0]) / math.sqrt(float(S[0, 0])) if S[0, 0] > 0 else None
            rejected, change = self.baro.consistency("baro", nis, z, t_ns=t_ns,
                                                     variance=float(S[0, 0]))
            if change:
                events.append(("baro_consistency", change))
        return rejected, events

    def _gnss(self, sensor: Sensor, t_ns: int, nu: np.ndarray,
              S: np.ndarray) -> tuple[bool, list[tuple[str, str]]]:
        """Each velocity attempt, fused or not, goes to the monitor; while it declares the
        receiver inconsistent, its position and velocity are rejected. The test is against the
        estimate, so it needs an aid independent of the receiver and the IMU (vision or ILS)
        fused within the reference window: without one, an inconsistency is as much the IMU's
        (a saturated or failing IMU: log171's last 14 s) as the receiver's, so nothing is
        tested and a rejected receiver is readmitted."""
        mon = self.gnss
        if not mon.enabled:
            return False, []
        ref = self._gnss_reference_ns
        if ref is None or t_ns - ref > self._reference_window_ns:
            if mon.inconsistent:
                mon.reset()
                return False, [("gnss_consistency", "GNSS receiver readmitted: no vision or ILS "
                                f"fused within {self.reference_window_s:g} s to test it against")]
            return False, []
        if sensor is Sensor.GNSS:
            return bool(mon.inconsistent), []
        rejected, words = mon.velocity(nu, S)
        return rejected, [("gnss_consistency", w) for w in words]
