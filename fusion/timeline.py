"""Time bookkeeping of the smoother: raw IMU buffer, state nodes, out-of-sequence placement.

Pure Python (no GTSAM), unit-tested on its own (``tests/test_fusion_timeline.py``).

**IMU.** A sample at ``t_i`` holds over ``[t_i, t_{i+1})`` (``docs/frames.md``). The buffer keeps
the raw samples covering the smoother window, so the preintegration between any two instants
``t_a < t_b`` is rebuilt exactly from the pieces

    [max(t_i, t_a), min(t_{i+1}, t_b))   for every sample i overlapping [t_a, t_b)

(:meth:`ImuBuffer.segment`), including partial intervals at both ends. An instant ``t`` is
*covered* once a sample with ``t_i >= t`` has arrived: only then is the sample holding just
before ``t`` known to extend to ``t``.

**Nodes.** State nodes sit at chosen instants: every multiple of ``node_spacing_ns`` on the
clock (grid nodes, created as the IMU passes them), every camera exposure announcement, and
the capture time of every measurement. Consecutive nodes are joined by one IMU interval. A
measurement at time ``t``

* on an existing node attaches to it;
* after the newest node appends a node at ``t`` (interval newest -> t);
* between nodes ``a < t < b`` **splits** the interval (a, b) into (a, t) and (t, b), both
  re-preintegrated from the buffer (never clamped to the nearest node);
* ahead of the IMU waits in a bounded buffer (:class:`PendingBuffer`) until the IMU covers it;
* older than the window (its left neighbour node older than ``newest - lag``) is rejected.

The node set is a function of the measurement times alone, so the graph (and, up to the
linearisation history, the estimate) does not depend on the order in which measurements arrive.
"""
from __future__ import annotations

import bisect
import enum
import heapq
import itertools
from dataclasses import dataclass, field
from typing import Any, Callable, Generic, Iterator, TypeVar

import numpy as np

from datasets.records import ImuSample

NS = 1_000_000_000
T = TypeVar("T")


class ImuRejection(enum.Enum):
    """Why an IMU sample was not buffered."""

    TIME_BACKWARDS = "imu_time_backwards"
    DUPLICATE = "imu_duplicate"
    ABSURD = "imu_absurd_value"


#: Physical bounds of an IMU sample: beyond them the sample is rejected as absurd.
MAX_SPECIFIC_FORCE_MPS2 = 50.0 * 9.80665
MAX_ANGULAR_RATE_RADPS = 35.0


class ImuBuffer:
    """Raw IMU samples in time order, trimmed to the smoother window.

    Args:
        max_gap_ns: a larger gap between consecutive samples is flagged (``last_gap_ns``).
    """

    def __init__(self, max_gap_ns: int) -> None:
        self._t: list[int] = []
        self._f: list[np.ndarray] = []
        self._w: list[np.ndarray] = []
        self.max_gap_ns = int(max_gap_ns)
        self.last_gap_ns = 0

    def __len__(self) -> int:
        return len(self._t)

    @property
    def latest_t_ns(self) -> int | None:
        """Start time of the newest sample (the IMU clock); ``None`` when empty."""
        return self._t[-1] if self._t else None

    @property
    def oldest_t_ns(self) -> int | None:
        return self._t[0] if self._t else None

    def append(self, sample: ImuSample) -> ImuRejection | None:
        """Buffer a sample; returns why it was rejected, or ``None``."""
        t = int(sample.t_ns)
        if self._t and t < self._t[-1]:
            return ImuRejection.TIME_BACKWARDS
        if self._t and t == self._t[-1]:
            return ImuRejection.DUPLICATE
        f = np.asarray(sample.f_BinB_mps2, dtype=float)
        w = np.asarray(sample.omega_BinB_radps, dtype=float)
        # NaN fails every comparison, Inf the bound: one reduction per vector
        if (f.shape != (3,) or w.shape != (3,)
                or not float(np.abs(f).max()) <= MAX_SPECIFIC_FORCE_MPS2
                or not float(np.abs(w).max()) <= MAX_ANGULAR_RATE_RADPS):
            return ImuRejection.ABSURD
        self.last_gap_ns = t - self._t[-1] if self._t else 0
        self._t.append(t)
        self._f.append(f)
        self._w.append(w)
        return None

    def covers(self, t_ns: int) -> bool:
        """True when the IMU is known over ``[oldest, t_ns]`` (a sample at or after ``t_ns``)."""
        return bool(self._t) and self._t[-1] >= t_ns and self._t[0] <= t_ns

    def starts_at(self, t_ns: int) -> bool:
        """A buffered sample starts exactly at ``t_ns`` (a preintegration that ends there can be
        continued piece by piece and stays bitwise the one computed in one go)."""
        i = bisect.bisect_left(self._t, t_ns)
        return i < len(self._t) and self._t[i] == t_ns

    def sample_at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(f, omega) of the sample holding at ``t_ns``."""
        i = bisect.bisect_right(self._t, t_ns) - 1
        if i < 0:
            raise ValueError(f"no IMU sample at or before t_ns={t_ns}")
        return self._f[i], self._w[i]

    def segment(self, t0_ns: int, t1_ns: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """The pieces ``(f_BinB_mps2, omega_BinB_radps, dt_s)`` covering ``[t0_ns, t1_ns)``.

        Raises:
            ValueError: ``t0_ns > t1_ns`` or the buffer does not cover the span.
        """
        if t0_ns > t1_ns:
            raise ValueError(f"segment from {t0_ns} to {t1_ns}: time backwards")
        if t0_ns == t1_ns:
            return []
        if not self._t or self._t[0] > t0_ns or self._t[-1] < t1_ns:
            raise ValueError(f"IMU buffer [{self.oldest_t_ns}, {self.latest_t_ns}] does not cover "
                             f"[{t0_ns}, {t1_ns}]")
        i = bisect.bisect_right(self._t, t0_ns) - 1
        out: list[tuple[np.ndarray, np.ndarray, float]] = []
        n = len(self._t)
        while i < n and self._t[i] < t1_ns:
            start = max(self._t[i], t0_ns)
            end = min(self._t[i + 1], t1_ns) if i + 1 < n else t1_ns
            if end > start:
                out.append((self._f[i], self._w[i], (end - start) / NS))
            i += 1
        return out

    def newest_piece(self, t0_ns: int) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The piece covering ``[t0_ns, latest)`` when it lies inside the previous sample (the
        common case of the output predictor advancing by one sample); ``None`` otherwise (use
        :meth:`segment`)."""
        t = self._t
        if len(t) >= 2 and t[-2] <= t0_ns < t[-1]:
            return self._f[-2], self._w[-2], (t[-1] - t0_ns) / NS
        return None

    def trim_before(self, t_ns: int) -> None:
        """Drop samples that end before ``t_ns`` (keep the one holding at ``t_ns``)."""
        i = bisect.bisect_right(self._t, t_ns) - 1
        if i > 0:
            del self._t[:i], self._f[:i], self._w[:i]


@dataclass(eq=False)
class Node:
    """A state node: ``index`` is its key number (X(index), V(index), B(index), Z(index)).

    Attributes:
        committed: its values and factors are in the smoother.
        grid: created by the node grid (on the IMU sample grid, used for NEES).
    """

    index: int
    t_ns: int
    committed: bool = False
    grid: bool = False


@dataclass(eq=False)
class Interval:
    """The IMU interval between two consecutive nodes.

    ``slots`` are the smoother's factor indices once committed (set by the graph), else empty.
    """

    left: Node
    right: Node
    slots: tuple[int, ...] = ()

    @property
    def committed(self) -> bool:
        return bool(self.slots)


class Placement(enum.Enum):
    EXISTING = "existing"
    APPENDED = "appended"
    SPLIT = "split"


@dataclass(frozen=True)
class NodeChange:
    """What :meth:`Timeline.ensure_node` did.

    ``removed`` is the interval replaced by a split (its committed slots must be removed from
    the smoother); ``added`` the new intervals; ``left`` the node the new one is predicted from.
    """

    node: Node
    placement: Placement
    left: Node | None = None
    removed: Interval | None = None
    added: tuple[Interval, ...] = ()


class Verdict(enum.Enum):
    """Where a measurement time stands relative to the timeline."""

    OK = "ok"
    TOO_OLD = "too_old"
    WAIT = "wait"
    AHEAD = "ahead_of_imu"
    NOT_INITIALISED = "not_initialised"


class Timeline:
    """Nodes and intervals of the window, and the acceptance rule for measurement times.

    Args:
        lag_ns: acceptance window: a time is accepted when its left neighbour node (or the node
            at that time) is not older than ``newest node - lag_ns``.
        node_spacing_ns: grid of the periodic nodes.
        max_ahead_ns: times more than this after the IMU clock are rejected (``AHEAD``).
        max_gap_ns: IMU gap flag threshold.
    """

    def __init__(self, lag_ns: int, node_spacing_ns: int, max_ahead_ns: int, max_gap_ns: int) -> None:
        self.lag_ns = int(lag_ns)
        self.node_spacing_ns = int(node_spacing_ns)
        self.max_ahead_ns = int(max_ahead_ns)
        self.imu = ImuBuffer(max_gap_ns)
        self._times: list[int] = []
        self._nodes: list[Node] = []
        self._intervals: dict[int, Interval] = {}  # by left node index
        self._counter = itertools.count()
        self._next_grid_ns: int | None = None

    # -- queries -----------------------------------------------------------------------------
    @property
    def nodes(self) -> list[Node]:
        """Nodes in time order (a copy)."""
        return list(self._nodes)

    @property
    def initialised(self) -> bool:
        return bool(self._nodes)

    @property
    def newest(self) -> Node:
        return self._nodes[-1]

    @property
    def oldest(self) -> Node:
        return self._nodes[0]

    def node_at(self, t_ns: int) -> Node | None:
        i = bisect.bisect_left(self._times, t_ns)
        if i < len(self._times) and self._times[i] == t_ns:
            return self._nodes[i]
        return None

    def intervals(self) -> list[Interval]:
        """Intervals in time order."""
        return [self._intervals[n.index] for n in self._nodes[:-1]]

    def interval_after(self, node: Node) -> Interval | None:
        return self._intervals.get(node.index)

    def acceptance_cutoff_ns(self) -> int:
        """Oldest node time a measurement may attach to or split after."""
        return self.newest.t_ns - self.lag_ns

    def verdict(self, t_ns: int) -> Verdict:
        """Can a measurement at ``t_ns`` be placed now?"""
        if not self._nodes:
            return Verdict.NOT_INITIALISED
        latest = self.imu.latest_t_ns
        if latest is None or t_ns > latest:
            if latest is not None and t_ns > latest + self.max_ahead_ns:
                return Verdict.AHEAD
            return Verdict.WAIT
        i = bisect.bisect_right(self._times, t_ns) - 1  # left neighbour (or the node itself)
        if i < 0 or self._times[i] < self.acceptance_cutoff_ns():
            return Verdict.TOO_OLD
        return Verdict.OK

    # -- changes -----------------------------------------------------------------------------
    def start(self, t_ns: int) -> Node:
        """Create the first node (initialisation) at ``t_ns``."""
        if self._nodes:
            raise ValueError("timeline already started")
        node = Node(next(self._counter), int(t_ns))
        self._times.append(node.t_ns)
        self._nodes.append(node)
        sp = self.node_spacing_ns
        self._next_grid_ns = (node.t_ns // sp + 1) * sp
        if node.t_ns % sp == 0:
            node.grid = True
        return node

    def ensure_node(self, t_ns: int, grid: bool = False) -> NodeChange:
        """The node at ``t_ns``, created (appended or by a split) if needed.

        The caller has checked :meth:`verdict` is ``OK``.
        """
        t_ns = int(t_ns)
        i = bisect.bisect_left(self._times, t_ns)
        if i < len(self._times) and self._times[i] == t_ns:
            node = self._nodes[i]
            node.grid = node.grid or grid
            return NodeChange(node, Placement.EXISTING)
        if i == 0:
            raise ValueError(f"t_ns={t_ns} is before the first node {self._times[0]}")
        node = Node(next(self._counter), t_ns, grid=grid)
        left = self._nodes[i - 1]
        self._times.insert(i, t_ns)
        self._nodes.insert(i, node)
        if i == len(self._nodes) - 1:  # appended after the newest
            iv = Interval(left, node)
            self._intervals[left.index] = iv
            return NodeChange(node, Placement.APPENDED, left, None, (iv,))
        right = self._nodes[i + 1]
        old = self._intervals[left.index]
        a, b = Interval(left, node), Interval(node, right)
        self._intervals[left.index] = a
        self._intervals[node.index] = b
        return NodeChange(node, Placement.SPLIT, left, old, (a, b))

    def due_grid_times(self) -> Iterator[int]:
        """Grid instants the IMU has reached that have no node yet (consumed as yielded)."""
        latest = self.imu.latest_t_ns
        while self._next_grid_ns is not None and latest is not None and self._next_grid_ns <= latest:
            t = self._next_grid_ns
            self._next_grid_ns += self.node_spacing_ns
            yield t

    def drop_before(self, marginalised: Callable[[int], bool]) -> list[Node]:
        """Remove the oldest nodes for which ``marginalised(t_ns)`` holds (the caller's mirror
        of the smoother's rule, on the very timestamps it gave GTSAM), never the newest.
        Returns them, oldest first; trims the IMU buffer to the new oldest node."""
        k = 0
        while k < len(self._nodes) - 1 and marginalised(self._nodes[k].t_ns):
            k += 1
        gone = self._nodes[:k]
        if k:
            for n in gone:
                self._intervals.pop(n.index, None)
            del self._nodes[:k], self._times[:k]
            self.imu.trim_before(self._nodes[0].t_ns)
        return gone

    def reset_to(self, node: Node) -> list[Node]:
        """Keep only ``node`` and the newer nodes (after a smoother failure); returns the
        dropped ones. The intervals after ``node`` become uncommitted."""
        i = self._nodes.index(node)
        gone = self._nodes[:i]
        for n in gone:
            self._intervals.pop(n.index, None)
        del self._nodes[:i], self._times[:i]
        for n in self._nodes:
            n.committed = False
        for iv in self._intervals.values():
            iv.slots = ()
        return gone


@dataclass(order=True)
class _Pending(Generic[T]):
    t_ns: int
    seq: int
    item: Any = field(compare=False)


class PendingBuffer(Generic[T]):
    """Measurements waiting for the IMU to reach their time, bounded, released in time order."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._heap: list[_Pending[T]] = []
        self._seq = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, t_ns: int, item: T) -> bool:
        """Queue ``item``; False (not queued) when the buffer is full."""
        if len(self._heap) >= self.capacity:
            return False
        heapq.heappush(self._heap, _Pending(int(t_ns), next(self._seq), item))
        return True

    def pop_until(self, t_ns: int) -> list[T]:
        """Items with time ``<= t_ns``, oldest first."""
        out: list[T] = []
        while self._heap and self._heap[0].t_ns <= t_ns:
            out.append(heapq.heappop(self._heap).item)
        return out

    def drain(self) -> list[T]:
        out = [p.item for p in sorted(self._heap)]
        self._heap.clear()
        return out
