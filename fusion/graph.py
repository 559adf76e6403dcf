"""The GTSAM side: an incremental fixed-lag smoother over IMU-linked state nodes.

State of node k (all in N): ``X(k)`` = Pose3 ``(R_BtoN, p_BinN)``, ``V(k)`` = ``v_BinN``,
``B(k)`` = ``imuBias.ConstantBias`` (accelerometer, gyro), ``Z(k)`` = baro bias (Vector1, m).

Factors between consecutive nodes a -> b (one :class:`fusion.timeline.Interval`):

* ``CombinedImuFactor(X_a, V_a, X_b, V_b, B_a, B_b)``: GTSAM preintegration of the raw IMU
  pieces over ``[t_a, t_b)`` (``ImuBuffer.segment``, partial first/last samples exact),
  linearised at the bias estimate of ``B_a``, with the bias random walk
  ``b_b = b_a + w, w ~ N(0, Q_rw (t_b - t_a))`` inside the factor;
* ``BetweenFactorVector(Z_a, Z_b, 0)``: the baro-bias random walk,
  ``z_b = z_a + w, w ~ N(0, q_baro^2 (t_b - t_a))``;
* with ``FusionOptions.gnss_bias``, ``BetweenFactorVector(G_a, G_b, 0)``: the GNSS receiver's
  correlated error ``G(k)`` (Vector3, N), a Gauss-Markov process of std sigma and correlation
  time tau as a random walk ``g_b = g_a + w, w ~ N(0, 2 sigma^2 (t_b - t_a) / tau)``;
* with ``FusionOptions.ils_bias`` (and predicted ILS attachment), the same for the localizer and
  glide-slope beam errors ``L(k)``, ``E(k)`` (Vector1, DDM);
* with ``FusionOptions.vision_bias`` (either vision attachment), per camera ``j`` the
  detector's slowly varying error ``W(k, j)`` (Vector6, in units of the fix's own standard
  deviations: the fix model is ``h(X) + L w``, ``L L^T`` the fix covariance), a Gauss-Markov
  process of std ``rho_k`` per component (``vision_bias_fraction``) and time constant tau as a random walk
  ``w_b = w_a + n, n ~ N(0, 2 diag(rho^2) (t_b - t_a) / tau)``; with
  ``vision_bias_from_first_fix`` (default) only on the camera's first fused fix's node and the
  newer ones, with the prior the walk reached since the start
  (:meth:`SmootherGraph.cover_vision_error`: the same estimate).

so every inserted value has a factor. Measurement factors come from ``fusion.factors``; the
predicted scalar measurements (``fusion.predicted.PredictedTerm``) queued for one update are
stacked into one factor per anchor node (``predicted_group_factor``: the same Gauss-Newton
system, one Python callback per anchor instead of one per measurement).

After an update the estimate is read per key (``calculateEstimate<T>(key)``) and cached until
the next update: the whole window's ``calculateEstimate()`` is never needed.

**Linearise once** (``FusionOptions.linearize_once``). Every marginalisation of GTSAM's
``IncrementalFixedLagSmoother`` (the smoother before :class:`FixedLagIsam2`) re-eliminated the
whole window, which is ISAM2's batch step (``recalculateBatch``: more than 65 % of the
variables affected), and the batch step re-linearises *every* factor, cached or not: with
Python ``CustomFactor``s that was ~60 Python callbacks and 10-20 ms per marginalising update.
:class:`FixedLagIsam2` no longer re-eliminates to marginalise, but a batch step can still
happen (start-up, a relinearisation deep in the window). Once the newest marginal is tight
(:attr:`SmootherGraph.converged`), each Python measurement factor (not the robust ones) is
linearised once at the current estimate and enters as a C++ ``LinearContainerFactor``
(:meth:`SmootherGraph.linearized`), the first-order model ``A (x - x0) + b`` in the tangent
space at ``x0``. The predicted measurements (``fusion.predicted``) are frozen from the Jacobians
their innovation gate already computed at that same estimate (:meth:`SmootherGraph.frozen`,
``FusionOptions.linearize_from_gate``): the same linear factor without evaluating the sensor
models a second time.

The smoother is :class:`FixedLagIsam2`: a plain ``gtsam.ISAM2`` whose elimination order is
constrained to time order, so the nodes leaving the window are leaves of the Bayes tree and
are marginalised by ``marginalizeLeaves`` alone (GTSAM's ``IncrementalFixedLagSmoother``
re-eliminated the window at each marginalisation). Known failure modes of GTSAM's fixed-lag
smoothers are kept away by construction:

* a factor on a key already marginalised (or marginalised in the same update) throws; the
  timeline never accepts such a measurement, and the lag given to GTSAM
  (``FusionOptions.smoother_lag_s``) exceeds the acceptance lag by one update period and one
  node spacing, so removals (interval splits) never touch a key being marginalised
  (borglab/gtsam#1679, #2478, #2479);
* removal never leaves a key without factors (a split removes one interval and adds two);
* the linear systems are solved by QR: Cholesky squares the condition number of the IMU
  information (integration noise 1e-8 against metre-level priors) and reports an
  "indeterminate linear system";
* factor slots are reused (``findUnusedFactorSlots``): otherwise GTSAM's factor vector keeps
  a null slot per removed or marginalised factor and grows with the length of the run;
* ``marginalizeLeaves`` on a key that is not a leaf corrupts the tree (the wheel's release
  build does not check): :class:`FixedLagIsam2` checks after each update that ISAM2
  re-eliminated nothing outside its time-ordered part and raises :class:`OrderingError`
  otherwise (never seen in the tests and benchmarks), which restarts the smoother.

Any exception from GTSAM is caught by the caller (:class:`fusion.filter.NavigationFilter`),
which re-initialises the smoother with priors from the last good estimate (:meth:`restart`).
"""
from __future__ import annotations

import bisect
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import gtsam
import numpy as np

from fusion.options import FusionOptions, ImuNoise
from fusion.predicted import PredictedTerm, predicted_group_factor, stacked_linearization
from fusion.timeline import NS, Interval, Node, Timeline


def X(i: int) -> int:
    return gtsam.symbol("x", i)


def V(i: int) -> int:
    return gtsam.symbol("v", i)


def B(i: int) -> int:
    return gtsam.symbol("b", i)


def Z(i: int) -> int:
    return gtsam.symbol("z", i)


def G(i: int) -> int:
    return gtsam.symbol("g", i)


def L(i: int) -> int:
    return gtsam.symbol("l", i)


def E(i: int) -> int:
    return gtsam.symbol("e", i)


#: the index bits of a ``gtsam.Symbol`` key (the character is in the top 8 bits)
_INDEX_MASK = (1 << 56) - 1

#: the character of the vision-error keys ``W`` (top 8 bits of a ``gtsam.Symbol`` key)
_W_CHAR = ord("w")

#: most cameras with a vision-error state (``W`` keys interleave node and camera numbers)
MAX_BIAS_CAMERAS = 16


def W(i: int, j: int = 0) -> int:
    """Key of the vision-error state of camera number ``j`` at node ``i``."""
    return gtsam.symbol("w", i * MAX_BIAS_CAMERAS + j)


def C(j: int) -> int:
    """Key of the mount correction of camera number ``j``."""
    return gtsam.symbol("c", j)


def vision_pose_corrected_factor(x_key: int, c_key: int, T_CtoB: gtsam.Pose3, R_NtoR: np.ndarray,
                                 T_meas: gtsam.Pose3, noise: gtsam.noiseModel.Base) -> gtsam.NonlinearFactor:
    """The vision pose factor (``fusion.factors.vision``) with a mount correction ``dT`` (key
    ``c_key``, right perturbation of the mount)::

        T_CtoR = T_NtoR X T_CtoB dT,   e = Log(T_meas^-1 T_CtoR)
        de/dxi_X = Jr^-1(e) Ad((T_CtoB dT)^-1),   de/dxi_dT = Jr^-1(e)

    (``vision_pose_residual`` evaluated with the corrected mount gives ``e`` and ``de/dxi_X``).
    """
    from fusion.factors.vision import vision_pose_residual

    R_NR = np.asarray(R_NtoR, float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        dT = values.atPose3(this.keys()[1])
        e, J = vision_pose_residual(values.atPose3(this.keys()[0]), T_CtoB.compose(dT), R_NR, T_meas)
        if jacobians is not None:
            jacobians[0] = J
            jacobians[1] = gtsam.Pose3.LogmapDerivative(e)
        return e

    return gtsam.CustomFactor(noise, [x_key, c_key], error)


def gnss_biased_position_factor(x_key: int, g_key: int, p_AinN_m: np.ndarray, p_AinB_m: np.ndarray,
                                noise: gtsam.noiseModel.Base) -> gtsam.NonlinearFactor:
    """GNSS antenna position with the receiver's correlated error ``g`` (state ``G(k)``, in N)::

        z = p_BinN + R_BtoN p_AinB + g + n,   e = h_gnss(X) + g - z,   de/dX = J_gnss, de/dg = I

    ``h_gnss`` and its Jacobian are ``fusion.factors.gnss.gnss_position_model``.
    """
    from fusion.factors.gnss import gnss_position_model

    z = np.asarray(p_AinN_m, float)
    lever = np.asarray(p_AinB_m, float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        h, J = gnss_position_model(pose.rotation().matrix(), np.asarray(pose.translation()), lever)
        if jacobians is not None:
            jacobians[0] = J
            jacobians[1] = np.eye(3)
        return h + values.atVector(this.keys()[1]) - z

    return gtsam.CustomFactor(noise, [x_key, g_key], error)


@dataclass
class NodeValue:
    """Estimate (or initial guess) of one node."""

    pose: gtsam.Pose3
    vel: np.ndarray
    bias: gtsam.imuBias.ConstantBias
    zb: float
    gb: np.ndarray = field(default_factory=lambda: np.zeros(3))  # GNSS bias, m (N)
    ilsb: np.ndarray = field(default_factory=lambda: np.zeros(2))  # ILS (loc, gs) bias, DDM
    #: vision-error state per camera number (whitened units, see the module docstring)
    wb: dict[int, np.ndarray] = field(default_factory=dict)

    def navstate(self) -> gtsam.NavState:
        return gtsam.NavState(self.pose, self.vel)


@dataclass
class NodeCovariance:
    """Marginal covariances of one node (pose tangent 6x6, velocity 3x3, bias 6x6, baro 1x1,
    GNSS bias 3x3)."""

    pose: np.ndarray
    vel: np.ndarray
    bias: np.ndarray
    zb: np.ndarray
    gb: np.ndarray = field(default_factory=lambda: np.eye(3))
    ilsb: np.ndarray = field(default_factory=lambda: np.eye(2))
    wb: dict[int, np.ndarray] = field(default_factory=dict)  # 6x6 per camera number


@dataclass
class _Batch:
    values: dict[int, NodeValue] = field(default_factory=dict)  # pending nodes by index
    nodes: dict[int, Node] = field(default_factory=dict)
    intervals: dict[int, Interval] = field(default_factory=dict)  # by id()
    removals: list[int] = field(default_factory=list)
    factors: list[tuple[gtsam.NonlinearFactor, object]] = field(default_factory=list)
    priors: list[gtsam.NonlinearFactor] = field(default_factory=list)
    #: stackable predicted measurements (``fusion.predicted.PredictedTerm``), one factor per
    #: anchor at commit
    predicted: list[tuple[PredictedTerm, object]] = field(default_factory=list)
    #: vision-error states new on committed nodes, (node index, camera) -> (node, value)
    w_values: dict[tuple[int, int], tuple[Node, np.ndarray]] = field(default_factory=dict)
    #: committed intervals that get the W random walk of cameras, by id() -> (interval, cameras)
    w_links: dict[int, tuple[Interval, list[int]]] = field(default_factory=dict)
    #: the prior of a camera's W chain, camera -> (its first node, value, covariance)
    w_priors: dict[int, tuple[Node, np.ndarray, np.ndarray]] = field(default_factory=dict)

    def empty(self) -> bool:
        return not (self.nodes or self.intervals or self.removals or self.factors or self.priors
                    or self.predicted or self.w_values or self.w_links or self.w_priors)

    def tags(self) -> list[object]:
        return [t for _, t in self.factors] + [t for _, t in self.predicted]



class CommitError(RuntimeError):
    """GTSAM raised during an update; ``tags`` are the measurement factors of the batch."""

    def __init__(self, message: str, tags: list[object]) -> None:
        super().__init__(message)
        self.tags = tags


def imu_params(noise: ImuNoise, gravity_mps2: float) -> gtsam.PreintegrationCombinedParams:
    """GTSAM preintegration parameters for NED (gravity (0, 0, +g)), continuous-time noise."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedD(float(gravity_mps2))
    p.setAccelerometerCovariance(np.eye(3) * noise.accel_noise_density ** 2)
    p.setGyroscopeCovariance(np.eye(3) * noise.gyro_noise_density ** 2)
    p.setIntegrationCovariance(np.eye(3) * noise.integration_sigma ** 2)
    p.setBiasAccCovariance(np.eye(3) * noise.accel_bias_rw ** 2)
    p.setBiasOmegaCovariance(np.eye(3) * noise.gyro_bias_rw ** 2)
    return p


def relinearize_thresholds(scale: float) -> gtsam.ISAM2ThresholdMap:
    """Per-variable ISAM2 relinearisation thresholds, ``scale`` times: pose 0.02 rad / 1 m,
    velocity 0.5 m/s, accelerometer bias 0.05 m/s^2, gyro bias 0.005 rad/s, camera mount
    correction 0.02 rad / 0.1 m. (A variable whose update stays below its threshold keeps its
    linearisation point; its delta still applies to the estimate.)

    The additive sensor-error states (baro bias ``Z``, GNSS error ``G``, ILS beam errors ``L``,
    ``E``, vision error ``W``) are never relinearised (infinite threshold): every factor on
    them is linear in them (random walks, priors, ``h(X) + b`` models, marginals), so a new
    linearisation point changes no Jacobian and no solution, only forces the re-elimination of
    the tree from that key up (before: 1 m, 0.5 m, 1e-3 DDM, 0.5; the old nodes' ``E`` alone
    crossed 5e-4 DDM on most relinearisation checks)."""
    m = gtsam.ISAM2ThresholdMap()
    for c, v in relinearize_threshold_values(scale).items():
        m.insert((c, v))
    return m


def relinearize_threshold_values(scale: float) -> dict[str, np.ndarray]:
    """The thresholds of :func:`relinearize_thresholds` by key character."""
    inf = np.inf
    return {"x": scale * np.array([0.02] * 3 + [1.0] * 3), "v": scale * np.array([0.5] * 3),
            "b": scale * np.array([0.05] * 3 + [0.005] * 3), "z": np.full(1, inf),
            "g": np.full(3, inf), "l": np.full(1, inf), "e": np.full(1, inf),
            "c": scale * np.array([0.02] * 3 + [0.1] * 3), "w": np.full(6, inf)}


class UpdateInfo(NamedTuple):
    """What one smoother update contained (:attr:`SmootherGraph.update_log`, diagnostics: the
    benchmark lists the slowest updates with it)."""

    t_ns: int  #: the newest node's time
    new_nodes: int
    intervals: int  #: IMU intervals added (a split adds two)
    removals: int  #: factor slots removed (committed intervals split, a moved W prior)
    factors: int  #: measurement factors (a stacked predicted group counts one)
    python: int  #: of them nonlinear Python factors (before ``linearize_once``, robust ones)
    converged: bool  #: ``linearize_once`` applied
    relin_check: bool  #: ISAM2 checked relinearisation in this update
    relinearized: int  #: variables relinearised
    reeliminated: int  #: variables re-eliminated
    whole_window: bool  #: the suffix was the whole window (ISAM2's batch step possible)
    keys: int  #: variables in the window after the update
    nodes: int  #: node times in the window after the update
    new_w: int  #: vision-error values new on committed nodes (a chain begun or extended)
    restart: bool  #: the first update after a restart (not in the filter's update timings)
    marginalised: int  #: variables marginalised since the previous update (its own step)


class OrderingError(RuntimeError):
    """:class:`FixedLagIsam2` found a key re-eliminated outside its time-ordered suffix."""


class FixedLagIsam2:
    """A fixed-lag smoother on a plain ``gtsam.ISAM2`` that marginalises with
    ``marginalizeLeaves`` alone, without re-eliminating the window.

    GTSAM's ``IncrementalFixedLagSmoother`` lets ISAM2 order the variables freely and, at each
    marginalisation, forces the leaving keys to the front by re-eliminating them and everything
    above them: with an IMU chain that is the whole window (ISAM2's batch step, every factor
    re-linearised), 2.5-4.5 ms per marginalising update. Here every update constrains the
    elimination order of the keys it re-eliminates to **time order** (``constrainedKeys``: one
    group per node time, the camera-mount keys last), so the Bayes tree stays a chain with the
    oldest node in the leaf and the newest at the root, and the keys that leave are always
    leaves: ``marginalizeLeaves`` just drops their cliques and keeps their marginal.

    The groups must be consecutive small numbers below the count of variables ISAM2
    re-eliminates (CCOLAMD refuses larger ones: "ccolamd failed"), and a key ISAM2 re-eliminates
    without a group would be ordered freely. So the update names its own re-eliminated set: the
    *suffix* of the window from the oldest node it touches (keys of the new factors and values,
    of the removed factors and, on the updates where ISAM2 checks relinearisation, the oldest
    node its partial check reaches, :meth:`_relinearisation_start`) plus one older node (its
    trailing keys can share a clique with the first; a relinearised key also marks the clique
    that has it in its separator, the next older node), passed as ``extraReelimKeys`` and
    numbered 1, 2, ... in time order; on relinearisation updates every key older than the
    touched part is a ``noRelinKeys``. In a time-ordered chain that suffix is what ISAM2
    re-eliminates anyway (the cliques of the touched keys and their ancestors), so forcing it
    costs little; when it is half the window or more, every key gets a group (ISAM2's batch
    step orders all of them). After the update the count of re-eliminated variables is
    checked against the suffix (:class:`OrderingError`).

    The API is the part of ``IncrementalFixedLagSmoother`` that ``SmootherGraph`` uses
    (``update``, ``timestamps``, ``calculateEstimate*``, ``marginalCovariance``,
    ``getISAM2``, ``getISAM2Result``), with the keys' times given to ``update`` as well.
    """

    #: the key-time of the camera-mount keys (never marginalised: the root of the tree)
    LAST = 1 << 62

    def __init__(self, lag_s: float, params: gtsam.ISAM2Params, thresholds: dict[str, np.ndarray],
                 relinearize_at_start: bool = True) -> None:
        self.lag_s = float(lag_s)
        self.isam = gtsam.ISAM2(params)
        self._skip = max(int(params.relinearizeSkip), 1)
        self._relin_at_start = bool(relinearize_at_start)
        #: the finite relinearisation thresholds, by key character code (the others: never)
        self._finite = {ord(c): np.asarray(v, float) for c, v in thresholds.items()
                        if np.all(np.isfinite(v))}
        self._order: list[int] = []  # the node times in the smoother, sorted (LAST: mounts)
        self._keys_at: dict[int, list[int]] = {}  # node time -> its keys
        self._stamp_at: dict[int, float] = {}  # node time -> marginalisation stamp, s
        self._time_of: dict[int, int] = {}  # key -> node time
        self._check: dict[int, np.ndarray] = {}  # keys with a finite threshold -> threshold
        self._newest_stamp = -math.inf
        self._count = 0
        self._result: gtsam.ISAM2Result | None = None
        self.marginalised = 0  # keys marginalised so far (diagnostics)
        #: the last update's (relinearisation checked, suffix was the whole window)
        self.last_update: tuple[bool, bool] = (False, False)

    # -- the IncrementalFixedLagSmoother API used by SmootherGraph ---------------------------
    def timestamps(self) -> dict[int, float]:
        """Stamp of every key in the smoother (the mounts: the newest)."""
        return {k: (self._newest_stamp if t == self.LAST else self._stamp_at[t])
                for k, t in self._time_of.items()}

    def getISAM2(self) -> gtsam.ISAM2:
        return self.isam

    def getISAM2Result(self) -> gtsam.ISAM2Result:
        return self._result

    def calculateEstimatePose3(self, key: int) -> gtsam.Pose3:
        return self.isam.calculateEstimatePose3(key)

    def calculateEstimateVector(self, key: int) -> np.ndarray:
        return self.isam.calculateEstimateVector(key)

    def calculateEstimateConstantBias(self, key: int) -> gtsam.imuBias.ConstantBias:
        return self.isam.calculateEstimateConstantBias(key)

    def marginalCovariance(self, key: int) -> np.ndarray:
        return self.isam.marginalCovariance(key)

    # -- update ------------------------------------------------------------------------------
    def _relinearisation_start(self, isam: gtsam.ISAM2) -> int:
        """Oldest node time ISAM2's partial relinearisation check reaches: it walks the tree
        from the root and descends into a clique's children only when one of the clique's keys
        (frontal or separator) has a delta above its threshold; on the time-ordered chain
        (one clique per node, its separator the next newer node) it stops after two
        consecutive nodes without such a key. (Keys older than this are passed as
        ``noRelinKeys``, so a deeper clique than predicted is never relinearised.)"""
        fixed = set(isam.getFixedVariables())  # ISAM2 never relinearises these
        nodes = [t for t in self._order if t != self.LAST]
        newest = nodes[-1] if nodes else self.LAST
        keys = [k for k in self._check if k not in fixed]
        exceed: set[int] = set()
        if keys:  # one vector of the deltas of those keys, one comparison
            d = np.abs(np.asarray(isam.getDelta().vector(keys)).ravel())
            th = np.concatenate([self._check[k] for k in keys])
            over = d > th
            if over.any():
                ends = np.cumsum([len(self._check[k]) for k in keys])
                for j in np.unique(np.searchsorted(ends, np.flatnonzero(over), side="right")):
                    t = self._time_of[keys[j]]
                    exceed.add(newest if t == self.LAST else t)  # the mounts sit in the root
        start = self.LAST
        newer = False
        for t in reversed(nodes):
            own = t in exceed
            if not (own or newer):
                break
            start = t
            newer = own
        return start

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               stamps: dict[int, float], removals: list[int], times: dict[int, int],
               marginalise: bool = True) -> None:
        """Add ``graph``/``values`` (``stamps``: the marginalisation stamp of each new key, s;
        ``times``: every new key's node time, for the ordering), remove the factor slots
        ``removals``, then (``marginalise``, else left to :meth:`marginalise`) marginalise
        every key with a stamp older than the newest stamp minus the lag
        (``IncrementalFixedLagSmoother``'s rule)."""
        isam = self.isam
        time_of = self._time_of
        new_at: dict[int, list[int]] = {}
        for k, t in times.items():
            if k not in time_of:
                new_at.setdefault(t, []).append(k)
        touched = set(new_at)
        for k in graph.keyVector():
            t = time_of.get(k)
            if t is not None:
                touched.add(t)
        if removals:
            factors = isam.getFactorsUnsafe()
            for slot in removals:
                for k in factors.at(slot).keys():
                    touched.add(time_of[k])
        self._count += 1
        relin_check = self._count % self._skip == 0 and bool(self._order)
        # the first updates after a (re)start relinearise every variable: the first estimate
        # (from GNSS or one fix, the yaw from the ground track) can be degrees off, and ISAM2's
        # partial check, every ``relinearizeSkip``-th update and walking from the newest node,
        # would leave the oldest nodes linearised there until they leave the window (the
        # key-features factor's Gauss-Newton step is exact only near the truth:
        # docs/fusion.md, "Noiseless")
        early = self._relin_at_start and self._count < self._skip and bool(self._order)
        relin_check = relin_check or early
        start = min(touched) if touched else self.LAST
        if relin_check:  # ISAM2 checks relinearisation in this update
            start = min(start, self._relinearisation_start(isam))
        order = self._order
        if new_at:
            order = list(order)
            for t in sorted(new_at):
                if t not in self._keys_at:
                    bisect.insort(order, t)
        # one node more: the trailing keys of the node before the start can share a clique with
        # it (the junction tree merges a clique into its parent when the separators nest) and
        # are then re-eliminated too; they must have their group
        first = max(bisect.bisect_left(order, start) - 1, 0)
        keys_at = self._keys_at
        n_old = sum(len(keys_at.get(t, ())) for t in order[first:])
        if early or 2 * n_old >= len(time_of):
            # (early: every variable is relinearised, so every clique re-eliminated) or
            # ISAM2 may take its batch step (65 % of the variables affected), which orders
            # every variable: all of them get a group, and all are re-eliminated so that the
            # groups stay below the count of re-eliminated variables
            first = 0
        constrained = gtsam.KeyGroupMap()
        reelim = gtsam.KeyList()
        for g, t in enumerate(order[first:], 1):
            for k in keys_at.get(t, ()):
                constrained.insert2(k, g)
                reelim.push_back(k)
            for k in new_at.get(t, ()):
                constrained.insert2(k, g)
        no_relin = None
        if relin_check and first > 0:
            # nothing older than ``start`` may be relinearised: a relinearised key marks the
            # cliques that have it in their separator (the next older node, here the extra
            # node of the suffix), and a relinearised key there would reach one node further
            no_relin = gtsam.KeyList()
            for t in order[:first + 1]:
                for k in keys_at.get(t, ()):
                    no_relin.push_back(k)
        self._result = isam.update(graph, values, list(removals), constrained, no_relin, reelim,
                                   early)
        self.last_update = (relin_check, first == 0)
        # the invariant, checked (two integers): ISAM2 re-eliminated no key outside the
        # suffix (it counts the affected keys plus the new factors' keys, a list, not a set).
        # A key outside has no group and may be ordered above a newer one; marginalising it
        # later would corrupt the tree (the wheel's release build does not check leaves), so
        # the update is refused and the caller restarts the smoother.
        n_re = self._result.getVariablesReeliminated()
        if n_re > reelim.size() + len(self._result.getObservedKeys()):
            name = gtsam.DefaultKeyFormatter
            raise OrderingError(
                f"ISAM2 re-eliminated {n_re} variables, more than the {reelim.size()} of the "
                f"time-ordered suffix and the {len(self._result.getObservedKeys())} new factors' "
                f"keys (suffix {[name(k) for k in reelim]}, marked "
                f"{[name(k) for k in self._result.getMarkedKeys()]}, observed "
                f"{[name(k) for k in self._result.getObservedKeys()]})")
        th = self._finite
        for t, ks in new_at.items():
            keys_at.setdefault(t, []).extend(ks)
            if t != self.LAST:
                self._stamp_at[t] = stamps[ks[0]]
            for k in ks:
                time_of[k] = t
                v = th.get(k >> 56)  # the key's character (gtsam.Symbol layout)
                if v is not None:
                    self._check[k] = v
        self._order = order
        self._newest_stamp = max(self._newest_stamp, max(stamps.values(), default=-math.inf))
        if marginalise:
            self.marginalise()

    def marginalise(self) -> int:
        """Marginalise every key stamped before the newest stamp minus the lag (the leaves of
        the time-ordered tree); returns how many."""
        cutoff = self._newest_stamp - self.lag_s
        n = 0
        while n < len(self._order) and self._order[n] != self.LAST and self._stamp_at[self._order[n]] < cutoff:
            n += 1
        if not n:
            return 0
        keys = gtsam.KeyList()
        count = 0
        for t in self._order[:n]:
            for k in self._keys_at.pop(t):
                keys.push_back(k)
                del self._time_of[k]
                self._check.pop(k, None)
                count += 1
            del self._stamp_at[t]
        del self._order[:n]
        self.isam.marginalizeLeaves(keys)
        self.marginalised += count
        return count


class SmootherGraph:
    """Pending batch + the fixed-lag smoother (:class:`FixedLagIsam2`).

    Args:
        options: fusion options (lag, relinearisation, baro random walk).
        imu_noise: resolved IMU noise.
        gravity_mps2: gravity magnitude (N frame, down).
        t0_ns: time origin of the smoother's float timestamps (seconds since ``t0_ns``).
        n_cameras: cameras with a vision-error state ``W(k, j)``, ``j < n_cameras``
            (``FusionOptions.vision_bias_states``; at most :data:`MAX_BIAS_CAMERAS`).
    """

    def __init__(self, options: FusionOptions, imu_noise: ImuNoise, gravity_mps2: float,
                 t0_ns: int, n_cameras: int = 0) -> None:
        self.options = options
        self.bias_cameras = tuple(range(n_cameras)) if options.vision_bias_states else ()
        if len(self.bias_cameras) > MAX_BIAS_CAMERAS:
            raise ValueError(f"vision_bias: at most {MAX_BIAS_CAMERAS} cameras, got {n_cameras}")
        self.params = imu_params(imu_noise, gravity_mps2)
        self.t0_ns = int(t0_ns)
        self.batch = _Batch()
        #: estimates of committed nodes read since the last update (filled lazily by
        #: :meth:`value`, cleared by every update); ``_est_ok`` is False after a failed update
        self._est: dict[int, NodeValue] = {}
        self._est_corr: dict[int, gtsam.Pose3] = {}
        self._est_ok = True
        #: preintegrations by (start time, bias bytes) -> (pim, end time), until the next update
        self._pim_cache: dict[tuple[int, bytes], tuple[gtsam.PreintegratedCombinedMeasurements, int]] = {}
        self.newest_committed: Node | None = None
        self.newest_cov: NodeCovariance | None = None
        self._converged: tuple[NodeCovariance, bool] | None = None  # :attr:`converged` of a marginal
        self._cov_t_ns: int | None = None
        self.update_times_s: deque[float] = deque(maxlen=10_000)  # the latest updates' wall time
        #: what the latest updates contained (:class:`UpdateInfo`), one per successful commit
        self.update_log: deque[UpdateInfo] = deque(maxlen=10_000)
        self._restarted = False
        self._marginalised_since = 0  # keys marginalised since the last update (update_log)
        self.removed_factors = 0  # factor slots removed by interval splits (diagnostics)
        #: camera mount corrections: camera number -> (value, prior covariance); always stamped
        #: with the newest time so GTSAM never marginalises them
        self.corrections: dict[int, tuple[gtsam.Pose3, np.ndarray]] = {}
        self._new_corrections: set[int] = set()
        #: the vision-error chains (``FusionOptions.vision_bias``): camera -> time of its oldest
        #: node with a ``W`` (every newer node has one: :meth:`cover_vision_error`); the cameras
        #: with a ``W`` at each node index (committed or in the batch); camera -> the random
        #: walk's reference ``(t_ns, value, covariance)`` (its prior at the initialisation or
        #: restart node), from which a chain's first prior is propagated; camera -> (first node,
        #: factor slot or None while in the batch) of the chain's prior
        self._w_start: dict[int, int] = {}
        self._w_at: dict[int, set[int]] = {}
        self._w_ref: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
        self._w_prior: dict[int, tuple[Node, int | None]] = {}
        self._new_smoother()

    def _new_smoother(self) -> None:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(relinearize_thresholds(self.options.relinearize_threshold))
        # relinearisation is checked every 10th update (once per second at the default 0.1 s
        # update period), and only in the cliques the update touches; the deltas apply to the
        # estimate at every update (measured: ~8 % less update time than every update, and
        # median 2.8 -> 1.9 ms with the partial check)
        p.relinearizeSkip = 10
        p.enablePartialRelinearizationCheck = True
        p.setFactorization("QR")
        # reuse the slots of removed and marginalised factors: GTSAM's factor vector (and the
        # cached linear factors) stay as long as the window instead of growing with the run
        # (measured over 3 min: 166 slots instead of 9 160, no update-time difference)
        p.findUnusedFactorSlots = True
        self.smoother = FixedLagIsam2(self.options.smoother_lag_s, p,
                                      relinearize_threshold_values(self.options.relinearize_threshold),
                                      self.options.relinearize_at_start)

    # -- time ------------------------------------------------------------------------------
    def stamp(self, t_ns: int) -> float:
        """Smoother timestamp of ``t_ns``: seconds since ``t0_ns`` rounded down to a multiple
        of ``marginalise_every_s`` (see :class:`~fusion.options.FusionOptions`)."""
        q = self.options.marginalise_every_s
        return math.floor((int(t_ns) - self.t0_ns) / NS / q) * q

    def marginalisation_cutoff_s(self, newest: Node) -> float:
        """Keys with a timestamp below this are marginalised by the update (GTSAM's rule)."""
        return self.stamp(newest.t_ns) - self.options.smoother_lag_s

    # -- values ----------------------------------------------------------------------------
    def value(self, node: Node) -> NodeValue:
        """Current estimate of a node (pending guess if not committed)."""
        return self.value_at(node.index)

    def value_at(self, i: int) -> NodeValue:
        """:meth:`value` of the node with index ``i``."""
        v = self.batch.values.get(i)
        if v is not None:
            return v
        v = self._est.get(i)
        if v is not None:
            return v
        if not self._est_ok:
            raise RuntimeError(f"no estimate of node {i}: the last smoother update failed")
        # per key from the smoother (GTSAM retracts only these keys; the full
        # calculateEstimate() of the ~600-key window cost 0.7 ms per update)
        s = self.smoother
        gb = (np.asarray(s.calculateEstimateVector(G(i)), float) if self.options.gnss_bias
              else np.zeros(3))
        ilsb = (np.array([s.calculateEstimateVector(L(i))[0], s.calculateEstimateVector(E(i))[0]])
                if self.options.ils_bias_states else np.zeros(2))
        v = NodeValue(s.calculateEstimatePose3(X(i)),
                      np.asarray(s.calculateEstimateVector(V(i)), float),
                      s.calculateEstimateConstantBias(B(i)),
                      float(s.calculateEstimateVector(Z(i))[0]), gb, ilsb,
                      {j: self._w_estimate(i, j) for j in sorted(self._w_at.get(i, ()))})
        self._est[i] = v
        return v

    def _w_estimate(self, i: int, j: int) -> np.ndarray:
        """``W(i, j)`` from the smoother, or its initial value while it waits in the batch."""
        pending = self.batch.w_values.get((i, j))
        if pending is not None:
            return pending[1]
        return np.asarray(self.smoother.calculateEstimateVector(W(i, j)), float)

    def preintegrate(self, timeline: Timeline, t0_ns: int, t1_ns: int,
                     bias: gtsam.imuBias.ConstantBias) -> gtsam.PreintegratedCombinedMeasurements:
        """Combined preintegration of the raw IMU over ``[t0_ns, t1_ns)``.

        The result is valid until the next call (use it at once: a ``CombinedImuFactor``
        copies it). Preintegrations are cached per start time and bias until the next update:
        the same span again (GNSS position and velocity, localizer and glide slope share their
        capture time; a new node's interval, integrated for its initial guess and again at the
        commit) returns the cached one, and a later end continues it when the cached end is the
        start of an IMU sample (the same integration steps as from scratch, bitwise; measured
        on the 60 s benchmark replay: 1 285 of 4 241 calls answered from the cache, no
        continuation, as the sensors' capture times do not fall on IMU sample starts; a
        continuation from inside a sample would not be bitwise, and ``copy.copy`` of a
        preintegration costs ~1 ms in the wheel)."""
        imu = timeline.imu
        key = (int(t0_ns), bias.vector().tobytes())
        hit = self._pim_cache.get(key)
        if hit is not None:
            pim, t_done = hit
            if t1_ns == t_done:
                return pim
            if t1_ns > t_done and imu.starts_at(t_done):
                for f, w, dt in imu.segment(t_done, t1_ns):
                    pim.integrateMeasurement(f, w, dt)
                self._pim_cache[key] = (pim, int(t1_ns))
                return pim
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias)
        for f, w, dt in imu.segment(t0_ns, t1_ns):
            pim.integrateMeasurement(f, w, dt)
        if len(self._pim_cache) < 256:
            self._pim_cache[key] = (pim, int(t1_ns))
        return pim

    def predict(self, timeline: Timeline, left: Node, t_ns: int) -> NodeValue:
        """Initial guess of a node at ``t_ns`` propagated from ``left``'s estimate."""
        lv = self.value(left)
        pim = self.preintegrate(timeline, left.t_ns, t_ns, lv.bias)
        nav = pim.predict(lv.navstate(), lv.bias)
        return NodeValue(nav.pose(), np.asarray(nav.velocity(), float), lv.bias, lv.zb, lv.gb,
                         lv.ilsb, dict(lv.wb))

    # -- batch -----------------------------------------------------------------------------
    def add_node(self, node: Node, value: NodeValue) -> None:
        if self.bias_cameras:  # a W of every camera whose chain has begun by the node's time
            cams = {j for j, t in self._w_start.items() if t <= node.t_ns}
            for j in [j for j in value.wb if j not in cams]:
                del value.wb[j]
            for j in cams:
                if j not in value.wb:
                    value.wb[j] = np.zeros(6)
            if cams:
                self._w_at[node.index] = cams
            else:
                self._w_at.pop(node.index, None)
        self.batch.nodes[node.index] = node
        self.batch.values[node.index] = value

    def add_intervals(self, added: tuple[Interval, ...], removed: Interval | None) -> None:
        if removed is not None:
            if removed.committed:
                self.batch.removals.extend(removed.slots)
            self.batch.intervals.pop(id(removed), None)
            self.batch.w_links.pop(id(removed), None)  # the halves get theirs at the commit
        for iv in added:
            self.batch.intervals[id(iv)] = iv

    def add_prior(self, node: Node, value: NodeValue, cov: NodeCovariance) -> None:
        i = node.index
        N = gtsam.noiseModel.Gaussian.Covariance
        self.batch.priors += [
            gtsam.PriorFactorPose3(X(i), value.pose, N(cov.pose)),
            gtsam.PriorFactorVector(V(i), value.vel, N(cov.vel)),
            gtsam.PriorFactorConstantBias(B(i), value.bias, N(cov.bias)),
            gtsam.PriorFactorVector(Z(i), np.array([value.zb]), N(cov.zb)),
        ]
        if self.options.gnss_bias:
            self.batch.priors.append(gtsam.PriorFactorVector(G(i), value.gb, N(cov.gb)))
        if self.options.ils_bias_states:
            self.batch.priors += [
                gtsam.PriorFactorVector(L(i), value.ilsb[:1], N(cov.ilsb[:1, :1])),
                gtsam.PriorFactorVector(E(i), value.ilsb[1:], N(cov.ilsb[1:, 1:]))]
        stationary = np.diag(self.options.vision_bias_rho ** 2)
        for j in self.bias_cameras:
            if j in self._w_start:  # a restart inside the chain: its prior moves to this node
                P = cov.wb.get(j)
                w = np.asarray(value.wb.get(j, np.zeros(6)), float)
                self._w_ref[j] = (node.t_ns, w, self.vision_error_prior(j, node.t_ns) if P is None else P)
                self._w_start[j] = node.t_ns
                self.batch.w_priors[j] = (node, w, self._w_ref[j][2])
                self._w_prior[j] = (node, None)
            elif j not in self._w_ref:  # the initialisation: where the random walk starts
                self._w_ref[j] = (node.t_ns, np.asarray(value.wb.get(j, np.zeros(6)), float),
                                  np.asarray(cov.wb.get(j, stationary), float))
                if not self.options.vision_bias_from_first_fix:  # W on every node from here
                    self._w_start[j] = node.t_ns
                    self._w_at.setdefault(i, set()).add(j)
                    self.batch.values[i].wb[j] = self._w_ref[j][1].copy()
                    self.batch.w_priors[j] = (node, self._w_ref[j][1], self._w_ref[j][2])
                    self._w_prior[j] = (node, None)

    def vision_error_prior(self, j: int, t_ns: int | None) -> np.ndarray:
        """Covariance of camera ``j``'s vision-error state at ``t_ns`` before any fix of the
        camera: the random walk from its reference, ``P_ref + 2 diag(rho^2) (t - t_ref) / tau``
        (what the chain of ``W`` from the reference node would give: nothing else acts on it)."""
        rho2 = self.options.vision_bias_rho ** 2
        ref = self._w_ref.get(j)
        if ref is None:
            return np.diag(rho2)
        t_ref, _, P = ref
        dt = 0.0 if t_ns is None else max(int(t_ns) - t_ref, 0) / NS
        return P + np.diag(2.0 * rho2 * dt / self.options.vision_bias_tau_s)

    def vision_error_cov(self, j: int) -> np.ndarray:
        """The gates' covariance of camera ``j``'s vision-error state: the newest marginal's,
        or, while that has no ``W`` of the camera, :meth:`vision_error_prior` at its time."""
        cov = self.newest_cov
        P = cov.wb.get(j) if cov is not None else None
        return P if P is not None else self.vision_error_prior(j, self._cov_t_ns)

    def cover_vision_error(self, timeline: Timeline, node: Node, j: int) -> None:
        """Give camera ``j``'s vision-error state to ``node`` and every newer node (the chain
        begins at a camera's first fused fix; a later-arriving older fix extends it back to its
        own node): ``W`` values (on committed nodes too), the random-walk factors of the
        intervals between them (committed intervals get them added, the batch's at the commit),
        and the chain's prior moved to ``node`` (the committed one removed), propagated from the
        camera's reference (:meth:`vision_error_prior`). A no-op when the chain covers ``node``."""
        start = self._w_start.get(j)
        if start is not None and start <= node.t_ns:
            return
        _, w_ref, _ = self._w_ref.get(j, (node.t_ns, np.zeros(6), None))
        b = self.batch
        for n in timeline.nodes:
            if n.t_ns < node.t_ns:
                continue
            if start is not None and n.t_ns >= start:
                break
            self._w_at.setdefault(n.index, set()).add(j)
            pending = b.values.get(n.index)
            if pending is not None:
                pending.wb[j] = np.array(w_ref, float)
            else:
                b.w_values[(n.index, j)] = (n, np.array(w_ref, float))
                cached = self._est.get(n.index)
                if cached is not None:  # read before: the new state's value until the update
                    cached.wb[j] = np.array(w_ref, float)
            iv = timeline.interval_after(n)
            if iv is not None and iv.committed:
                b.w_links.setdefault(id(iv), (iv, []))[1].append(j)
        old = self._w_prior.get(j)
        if old is not None and old[1] is not None:
            b.removals.append(old[1])
        b.w_priors[j] = (node, np.array(w_ref, float), self.vision_error_prior(j, node.t_ns))
        self._w_prior[j] = (node, None)
        self._w_start[j] = node.t_ns

    def ensure_correction(self, j: int, prior_cov: np.ndarray) -> None:
        """Add the mount-correction state of camera ``j`` (identity, prior ``prior_cov``)."""
        if j not in self.corrections:
            self.corrections[j] = (gtsam.Pose3(), np.asarray(prior_cov, float))
            self._new_corrections.add(j)

    def correction(self, j: int) -> gtsam.Pose3:
        """Current estimate of camera ``j``'s mount correction."""
        if j in self._new_corrections:
            return self.corrections[j][0]
        c = self._est_corr.get(j)
        if c is None:
            if not self._est_ok or not self.smoother.getISAM2().valueExists(C(j)):
                return self.corrections[j][0]
            c = self._est_corr[j] = self.smoother.calculateEstimatePose3(C(j))
        return c

    def add_factor(self, factor: gtsam.NonlinearFactor | PredictedTerm, tag: object,
                   timeline: Timeline | None = None) -> None:
        """Queue a measurement factor; a :class:`~fusion.predicted.PredictedTerm` is stacked at
        commit with the other terms of its anchor (one Python factor per anchor and update).
        With ``timeline``, a factor on a vision-error state ``W(i, j)`` its chain does not
        cover yet (the camera's first fix, or a late one before it) extends the chain
        (:meth:`cover_vision_error`)."""
        if timeline is not None and self.bias_cameras:
            keys = factor.keys if isinstance(factor, PredictedTerm) else factor.keys()
            for key in keys:
                if key >> 56 == _W_CHAR:
                    i, j = divmod(key & _INDEX_MASK, MAX_BIAS_CAMERAS)
                    if j not in self._w_at.get(i, ()):
                        node = next((n for n in timeline.nodes if n.index == i), None)
                        if node is None:
                            raise ValueError(f"vision-error state of node {i}: no such node in the window")
                        self.cover_vision_error(timeline, node, j)
        if isinstance(factor, PredictedTerm) and factor.stackable:
            self.batch.predicted.append((factor, tag))
            return
        self.batch.factors.append((factor, tag))  # a vector PredictedTerm: its factor at commit

    def drop_factors(self) -> list[object]:
        """Forget the queued measurement factors; returns their tags."""
        tags = self.batch.tags()
        self.batch.factors.clear()
        self.batch.predicted.clear()
        return tags

    @property
    def converged(self) -> bool:
        """The newest marginal is tight enough to linearise measurements once
        (``FusionOptions.linearize_once``)."""
        cov = self.newest_cov
        if cov is None or not self.options.linearize_once:
            return False
        hit = self._converged
        if hit is not None and hit[0] is cov:  # the marginal changes every covariance_period_s
            return hit[1]
        o = self.options
        d = np.diag(cov.pose)
        ok = bool(np.all(d[:3] <= math.radians(o.linearize_once_rotation_sigma_deg) ** 2)
                  and np.all(d[3:] <= o.linearize_once_position_sigma_m ** 2))
        self._converged = (cov, ok)
        return ok

    def _key_value(self, key: int, values: gtsam.Values) -> None:
        """Insert the current estimate of ``key`` into ``values``."""
        c, n = chr(key >> 56), key & _INDEX_MASK  # gtsam.Symbol's layout, without the object
        if c == "c":
            values.insert(j=key, pose3=self.correction(n))
            return
        if c == "w":
            i, j = divmod(n, MAX_BIAS_CAMERAS)
            pending = self.batch.w_values.get((i, j))
            w = pending[1] if pending is not None else self.value_at(i).wb[j]
            values.insert(j=key, vector=np.asarray(w, float))
            return
        v = self.value_at(n)
        if c == "x":
            values.insert(j=key, pose3=v.pose)
        elif c == "v":
            values.insert(j=key, vector=np.asarray(v.vel, float))
        elif c == "b":
            values.insert(j=key, constant_bias=v.bias)
        elif c == "z":
            values.insert(j=key, vector=np.array([v.zb]))
        elif c == "g":
            values.insert(j=key, vector=np.asarray(v.gb, float))
        elif c == "l":
            values.insert(j=key, vector=np.asarray(v.ilsb[:1], float))
        elif c == "e":
            values.insert(j=key, vector=np.asarray(v.ilsb[1:], float))
        else:
            raise ValueError(f"no estimate for key {gtsam.DefaultKeyFormatter(key)}")

    def linearized(self, factor: gtsam.NonlinearFactor) -> gtsam.NonlinearFactor:
        """``factor`` linearised once at the current estimate, as a C++
        ``LinearContainerFactor`` (``e(x) = A (x - x0) + b`` in the tangent space at ``x0``): no
        Python callback in any later relinearisation or marginalisation."""
        values = gtsam.Values()
        for key in factor.keys():
            self._key_value(key, values)
        return gtsam.LinearContainerFactor(factor.linearize(values), values)

    def frozen(self, terms: list[PredictedTerm], values: gtsam.Values) -> gtsam.NonlinearFactor:
        """The predicted ``terms`` (one vector term, or the stackable terms of one anchor) as a
        ``LinearContainerFactor`` linearised at the current estimate from the Jacobians the gate
        computed there (:attr:`PredictedTerm.lin`, :func:`fusion.predicted.stacked_linearization`):
        the same linear factor as :meth:`linearized` of their nonlinear factor, without a
        second evaluation of the sensor models (one constant callback instead of the models,
        the prediction and the chain rule again; ``docs/fusion.md`` has the figures). The
        estimates of the keys are added to ``values`` (shared by the factors of one commit).

        The gate and this linearisation see the same estimate: both read it through
        :meth:`value_at`, which changes only at an update, and a term is gated and committed
        between the same two updates (a failed update drops the batch)."""
        keys, jac, e, noise = stacked_linearization(terms)
        for key in keys:
            if not values.exists(key):
                self._key_value(key, values)

        def error(this: gtsam.CustomFactor, v: gtsam.Values, jacobians) -> np.ndarray:
            # called once, by the linearize() below, at ``values`` (the gate's estimate)
            if jacobians is not None:
                for j, J in enumerate(jac):
                    jacobians[j] = J
            return e

        return gtsam.LinearContainerFactor(gtsam.CustomFactor(noise, keys, error).linearize(values), values)

    def _measurement_factor(self, factor: gtsam.NonlinearFactor, freeze: bool) -> gtsam.NonlinearFactor:
        if freeze and isinstance(factor, gtsam.CustomFactor):
            noise = factor.noiseModel()
            if not isinstance(noise, gtsam.noiseModel.Robust):  # robust weights stay iterated
                return self.linearized(factor)
        return factor

    # -- commit ----------------------------------------------------------------------------
    def commit(self, timeline: Timeline, defer_marginalisation: bool = False
               ) -> list[tuple[Node, NodeValue, tuple[np.ndarray, np.ndarray] | None]]:
        """Send the batch to the smoother, then (unless ``defer_marginalisation``: the caller
        calls :meth:`marginalise` once it has read the new estimate) marginalise the nodes older
        than the lag and return them as :meth:`marginalise` does.

        Raises:
            CommitError: GTSAM raised; the smoother is then unusable (call :meth:`restart`).
        """
        b = self.batch
        if b.empty():
            return []
        t_start = time.perf_counter()
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        with_g = self.options.gnss_bias
        with_ils = self.options.ils_bias_states
        w_at = self._w_at
        per_iv = 2 + int(with_g) + 2 * int(with_ils)  # interval factors besides the W walks
        w_rate = self.options.vision_bias_rho * np.sqrt(2.0 / self.options.vision_bias_tau_s)
        g_rate = self.options.gnss_bias_sigma_m * np.sqrt(2.0 / self.options.gnss_bias_tau_s)
        o = self.options
        l_rate = np.array([o.ils_bias_sigma_loc_ddm, o.ils_bias_sigma_gs_ddm]) * np.sqrt(2.0 / o.ils_bias_tau_s)
        times: dict[int, int] = {}  # every new key's node time (the elimination order)
        for i, v in b.values.items():
            n_stamps = len(stamps)
            s = self.stamp(b.nodes[i].t_ns)
            values.insert(j=X(i), pose3=v.pose)
            values.insert(j=V(i), vector=v.vel)
            values.insert(j=B(i), constant_bias=v.bias)
            values.insert(j=Z(i), vector=np.array([v.zb]))
            stamps.update({X(i): s, V(i): s, B(i): s, Z(i): s})
            if with_g:
                values.insert(j=G(i), vector=np.asarray(v.gb, float))
                stamps[G(i)] = s
            if with_ils:
                values.insert(j=L(i), vector=np.asarray(v.ilsb[:1], float))
                values.insert(j=E(i), vector=np.asarray(v.ilsb[1:], float))
                stamps[L(i)] = s
                stamps[E(i)] = s
            for j in sorted(w_at.get(i, ())):
                values.insert(j=W(i, j), vector=np.asarray(v.wb[j], float))
                stamps[W(i, j)] = s
            if len(stamps) > n_stamps:
                times.update(dict.fromkeys(list(stamps)[n_stamps:], b.nodes[i].t_ns))
        for (i, j), (node, w) in b.w_values.items():  # W new on committed nodes
            values.insert(j=W(i, j), vector=np.asarray(w, float))
            stamps[W(i, j)] = self.stamp(node.t_ns)
            times[W(i, j)] = node.t_ns
        for f in b.priors:
            graph.add(f)
        n_slot = len(b.priors)  # position of the next factor in the update's new factors
        w_prior_at: list[tuple[int, Node, int]] = []
        for j, (node, w, P) in sorted(b.w_priors.items()):
            graph.add(gtsam.PriorFactorVector(W(node.index, j), np.asarray(w, float),
                                              gtsam.noiseModel.Gaussian.Covariance(np.asarray(P, float))))
            w_prior_at.append((j, node, n_slot))
            n_slot += 1
        for j in sorted(self._new_corrections):
            value, cov = self.corrections[j]
            values.insert(j=C(j), pose3=value)
            graph.add(gtsam.PriorFactorPose3(C(j), value, gtsam.noiseModel.Gaussian.Covariance(cov)))
        n_corr = len(self._new_corrections)
        n_slot += n_corr
        newest_stamp = self.stamp(timeline.newest.t_ns)
        for j in self.corrections:
            stamps[C(j)] = newest_stamp
            times[C(j)] = FixedLagIsam2.LAST
        ivs = sorted(b.intervals.values(), key=lambda iv: iv.left.t_ns)
        q2 = self.options.baro_bias_rw_m ** 2
        iv_at: list[tuple[Interval, int, int, bool]] = []  # (interval, first slot, count, added)
        for iv in ivs:
            a, c = iv.left, iv.right
            pim = self.preintegrate(timeline, a.t_ns, c.t_ns, self.value(a).bias)
            graph.add(gtsam.CombinedImuFactor(X(a.index), V(a.index), X(c.index), V(c.index),
                                              B(a.index), B(c.index), pim))
            dt = (c.t_ns - a.t_ns) / NS
            sigma = max(np.sqrt(q2 * dt), 1e-6)
            graph.add(gtsam.BetweenFactorVector(Z(a.index), Z(c.index), np.zeros(1),
                                                gtsam.noiseModel.Isotropic.Sigma(1, sigma)))
            if with_g:
                graph.add(gtsam.BetweenFactorVector(
                    G(a.index), G(c.index), np.zeros(3),
                    gtsam.noiseModel.Diagonal.Sigmas(np.maximum(g_rate * np.sqrt(dt), 1e-9))))
            if with_ils:
                for key, rate in ((L, l_rate[0]), (E, l_rate[1])):
                    graph.add(gtsam.BetweenFactorVector(
                        key(a.index), key(c.index), np.zeros(1),
                        gtsam.noiseModel.Isotropic.Sigma(1, max(rate * np.sqrt(dt), 1e-12))))
            cams = sorted(w_at.get(a.index, ()))  # the chain goes on to the newest node
            for j in cams:
                graph.add(gtsam.BetweenFactorVector(
                    W(a.index, j), W(c.index, j), np.zeros(6),
                    gtsam.noiseModel.Diagonal.Sigmas(np.maximum(w_rate * np.sqrt(dt), 1e-9))))
            iv_at.append((iv, n_slot, per_iv + len(cams), False))
            n_slot += per_iv + len(cams)
        for iv, cams in b.w_links.values():  # committed intervals inside a new part of a chain
            dt = (iv.right.t_ns - iv.left.t_ns) / NS
            for j in sorted(cams):
                graph.add(gtsam.BetweenFactorVector(
                    W(iv.left.index, j), W(iv.right.index, j), np.zeros(6),
                    gtsam.noiseModel.Diagonal.Sigmas(np.maximum(w_rate * np.sqrt(dt), 1e-9))))
            iv_at.append((iv, n_slot, len(cams), True))
            n_slot += len(cams)
        freeze = self.converged
        from_gate = freeze and self.options.linearize_from_gate
        lin_values = gtsam.Values()  # the linearisation point of the frozen factors
        n_meas = n_python = 0  # measurement factors, of them nonlinear Python ones (update_log)
        for f, _ in b.factors:
            n_meas += 1
            if isinstance(f, PredictedTerm):
                if from_gate and f.lin is not None and not isinstance(f.noise, gtsam.noiseModel.Robust):
                    graph.add(self.frozen([f], lin_values))
                    continue
                f = f.factor()
            f = self._measurement_factor(f, freeze)
            n_python += isinstance(f, gtsam.CustomFactor)
            graph.add(f)
        groups: dict[int, list[PredictedTerm]] = {}
        for term, _ in b.predicted:
            groups.setdefault(term.x_key, []).append(term)
        for terms in groups.values():
            n_meas += 1
            if from_gate and all(t.lin is not None for t in terms):
                graph.add(self.frozen(terms, lin_values))
            else:
                f = self._measurement_factor(predicted_group_factor(terms), freeze)
                n_python += isinstance(f, gtsam.CustomFactor)
                graph.add(f)
        newest = timeline.newest
        try:
            self.smoother.update(graph, values, stamps, list(b.removals), times, False)
            self.removed_factors += len(b.removals)
            slots = list(self.smoother.getISAM2Result().getNewFactorsIndices())
            self._est.clear()
            self._est_corr.clear()
            self._pim_cache.clear()
        except (RuntimeError, ValueError, IndexError) as exc:
            self._est_ok = False  # keep what was read before; the smoother is not trusted
            tags = b.tags()
            raise CommitError(f"GTSAM update failed ({len(b.values)} new nodes, "
                              f"{len(ivs)} intervals, {len(b.tags())} measurement factors, "
                              f"{len(b.removals)} removals, newest node t={newest.t_ns} ns): "
                              f"{str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}",
                              tags) from exc
        self._new_corrections.clear()
        for iv, k, n, added in iv_at:
            iv.slots = (iv.slots if added else ()) + tuple(slots[k:k + n])
        for j, node, k in w_prior_at:
            if self._w_prior.get(j, (None,))[0] is node:
                self._w_prior[j] = (node, slots[k])
        for node in b.nodes.values():
            node.committed = True
        self.batch = _Batch()
        self.newest_committed = newest
        self.update_times_s.append(time.perf_counter() - t_start)
        relin_check, whole = self.smoother.last_update
        res = self.smoother.getISAM2Result()
        self.update_log.append(UpdateInfo(
            newest.t_ns, len(b.values), len(ivs), len(b.removals), n_meas, n_python, freeze, relin_check,
            res.getVariablesRelinearized(), res.getVariablesReeliminated(), whole,
            len(self.smoother._time_of), len(self.smoother._order), len(b.w_values), self._restarted,
            self._marginalised_since))
        self._restarted = False
        self._marginalised_since = 0
        if defer_marginalisation:
            return []
        return self.marginalise(timeline)

    def marginalise(self, timeline: Timeline) -> list[tuple[Node, NodeValue, tuple[np.ndarray, np.ndarray] | None]]:
        """Refresh the newest node's marginal covariance (every ``covariance_period_s``) and
        marginalise the nodes older than the lag (after :meth:`commit` with
        ``defer_marginalisation``; a no-op when there are none). Returns them, oldest first,
        with their estimates and, for grid nodes on multiples of
        ``smoothed_covariance_period_s``, their (pose, velocity) marginal covariances, both read
        after the update, just before the marginalisation; removes them from ``timeline``.

        Raises:
            CommitError: GTSAM raised (no measurement tags: the update itself succeeded).
        """
        if self.newest_committed is None or not timeline.nodes:
            return []
        newest = self.newest_committed
        period = int(self.options.covariance_period_s * NS)
        if self._cov_t_ns is None or newest.t_ns - self._cov_t_ns >= period:
            # the newest node's marginal for the gates (every covariance_period_s): here, after
            # the new estimate is out and before the next measurement is gated
            try:
                self.newest_cov = self.covariance(newest)
            except (RuntimeError, ValueError, IndexError) as exc:
                self._est_ok = False
                raise CommitError(f"GTSAM marginal covariance failed: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}", []) from exc
            self._cov_t_ns = newest.t_ns
        cutoff = self.marginalisation_cutoff_s(timeline.newest)
        leaving = []
        try:
            for node in timeline.nodes[:-1]:
                if self.stamp(node.t_ns) >= cutoff:
                    break
                if node.committed:
                    cov = self.pose_vel_covariance(node) if self.wants_covariance(node) else None
                    leaving.append((node, self.value(node), cov))
            if leaving:
                self._marginalised_since += self.smoother.marginalise()
        except (RuntimeError, ValueError, IndexError) as exc:
            self._est_ok = False
            raise CommitError(f"GTSAM marginalisation failed ({len(leaving)} nodes leaving): "
                              f"{str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}",
                              []) from exc
        if leaving:
            for node in timeline.drop_before(lambda t: self.stamp(t) < cutoff):
                self._w_at.pop(node.index, None)
                for j, (first, _) in list(self._w_prior.items()):
                    if first is node:  # marginalised with its node: never removed now
                        del self._w_prior[j]
        return leaving

    def covariance(self, node: Node) -> NodeCovariance:
        """Marginal covariances of a committed node (about 0.5 ms per key)."""
        i, s = node.index, self.smoother
        gb = s.marginalCovariance(G(i)) if self.options.gnss_bias else np.eye(3)
        ilsb = (np.diag([s.marginalCovariance(L(i))[0, 0], s.marginalCovariance(E(i))[0, 0]])
                if self.options.ils_bias_states else np.eye(2))
        return NodeCovariance(s.marginalCovariance(X(i)), s.marginalCovariance(V(i)),
                              s.marginalCovariance(B(i)), s.marginalCovariance(Z(i)), gb, ilsb,
                              {j: s.marginalCovariance(W(i, j)) for j in sorted(self._w_at.get(i, ()))
                               if (i, j) not in self.batch.w_values})

    def wants_covariance(self, node: Node) -> bool:
        """Whether a leaving node's marginals are published (see ``smoothed_covariance_period_s``)."""
        period = int(round(self.options.smoothed_covariance_period_s * NS))
        return node.grid and period > 0 and node.t_ns % period == 0

    def pose_vel_covariance(self, node: Node) -> tuple[np.ndarray, np.ndarray]:
        """Marginal (pose 6x6, velocity 3x3) covariances of a committed node.

        Not through ISAM2's ``marginalCovariance``: the Bayes tree is rooted at the newest
        node, so an old node's marginal needs the shortcut from its clique to the root, rebuilt
        after every update (3.4 ms for the oldest node of a 14-node window). Instead the
        smoother's factors are linearised at its linearisation point (the same linear system
        ISAM2 holds; 0.2 ms, the Python factors already converted by ``linearize_once``) and
        every other variable is eliminated (``GaussianFactorGraph.marginal``, 0.6 ms): the
        joint information of ``(X, V)``, inverted. Same figures as ``marginalCovariance`` to
        ~1e-7 relative (``tests/test_fusion.py``)."""
        i = node.index
        isam = self.smoother.getISAM2()
        gf = isam.getFactorsUnsafe().linearize(isam.getLinearizationPoint())
        kx, kv = X(i), V(i)
        order = gtsam.Ordering()
        order.push_back(kx)
        order.push_back(kv)
        try:  # QR, as the smoother (Cholesky squares the IMU information's condition number)
            info = gf.marginal([kx, kv], gtsam.EliminateQR).augmentedHessian(order)[:-1, :-1]
            cov = np.linalg.inv(0.5 * (info + info.T))
        except (RuntimeError, np.linalg.LinAlgError):
            return self.smoother.marginalCovariance(kx), self.smoother.marginalCovariance(kv)
        return cov[:6, :6].copy(), cov[6:, 6:].copy()

    def restart(self, timeline: Timeline, node: Node, value: NodeValue,
                cov: NodeCovariance) -> list[Node]:
        """Fresh smoother holding ``node`` (with priors from ``value``/``cov``) and the newer,
        uncommitted nodes; the older ones are dropped from the timeline and returned."""
        for j in list(self.corrections):  # re-added with their last estimate, prior as before
            self.corrections[j] = (self.correction(j), self.corrections[j][1])
            self._new_corrections.add(j)
        newer = [n for n in timeline.nodes if n.t_ns > node.t_ns]
        newer_values: dict[int, NodeValue | None] = {}
        for n in newer:
            try:
                newer_values[n.index] = self.value(n)
            except RuntimeError:  # not read before the failed update: predicted below
                newer_values[n.index] = None
        gone = timeline.reset_to(node)
        # the vision-error chains: one begun before ``node`` goes on from it (its prior there,
        # add_prior); one begun after it was begun by the failed batch's fixes, dropped
        for j, t in list(self._w_start.items()):
            if t > node.t_ns:
                del self._w_start[j]
            else:
                self._w_start[j] = node.t_ns
        self._w_at.clear()
        self._w_prior.clear()
        self._new_smoother()
        self._pim_cache.clear()
        self._est.clear()
        self._est_corr.clear()
        self._est_ok = True
        self.newest_committed = None
        self.batch = _Batch()
        self.add_node(node, value)
        self.add_prior(node, value, cov)
        prev = node
        for n in newer:
            nv = newer_values[n.index]
            if nv is None:  # propagate from the previous node with the raw IMU
                try:
                    nv = self.predict(timeline, prev, n.t_ns)
                except ValueError:
                    nv = self.value(prev)
            self.add_node(n, nv)
            prev = n
        for iv in timeline.intervals():
            self.batch.intervals[id(iv)] = iv
        self.newest_cov = cov
        self._cov_t_ns = node.t_ns
        self._restarted = True
        self._marginalised_since = 0
        return gone
