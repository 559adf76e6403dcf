"""Experiment campaigns: fault scenarios x seeds x parameter sweeps, run in parallel.

```toml
name = "gnss-failure"
description = "GNSS failures of the seed paper and the classical GNSS faults"
scenarios = ["gnss-loss", "sbas-loss", "gnss-ramp"]   # fault-scenario built-ins or paths
seeds = { first = 0, count = 10 }                     # or a list: seeds = [1, 2, 3]

[[sweep]]                                             # every combination of every sweep
key = "fault[0].from_distance_m"                      # a dotted key of the scenario file
values = [700.0, 500.0]
```

:func:`load_campaign` checks the whole campaign (every scenario with every sweep combination
loads) before anything runs; :meth:`Campaign.runs` expands it into :class:`RunSpec` values in a
fixed order (scenario, then sweep combination, then seed). :func:`run_one` is the worker: it
simulates the approach with the run's seed, applies the faults (each fault's random stream
seeded from its own ``seed`` and the run's), runs the integrity monitor over the records in
arrival order and computes the metrics of ``faults.metrics``. Any exception inside a run is
recorded in its row (``error``) and never stops the campaign.

:func:`execute` runs the specs in a local process pool (``workers`` processes, started with
``spawn``) or on a Dask distributed cluster (``dask_address``); results come back in run order
whatever the order of completion, so a campaign's table does not depend on the executor.
"""
from __future__ import annotations

import concurrent.futures
import itertools
import json
import logging
import math
import multiprocessing
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pydantic

from datasets import config
from datasets.errors import ConfigError, RunwaynavError
from datasets.simulator import simulate
from faults import metrics
from faults.context import context_for_simulation
from faults.models import apply_faults
from faults.scenario import FaultScenario, load_fault_scenario, resolve
from fusion.integrity import IntegrityMonitor
from fusion.outputs import FilterEvent, IntegrityEvent, IntegrityStatus, StateEstimate

log = logging.getLogger("runwaynav.faults.experiment")

#: progress(done, total) callback
Progress = Callable[[int, int], None]
#: the first columns of every row, before the sweep keys
HEAD_COLUMNS = ("run", "scenario", "seed")
#: the last columns of every row
TAIL_COLUMNS = ("error", "cpu_s", "wall_s")
#: columns that depend on the machine, not on the run (left out of determinism comparisons)
TIMING_COLUMNS = ("cpu_s", "wall_s")
FORMATS = ("csv", "parquet")


class _Seeds(config.Schema):
    first: int = pydantic.Field(0, ge=0, lt=2**62)
    count: int = pydantic.Field(ge=1, le=1_000_000)


class _Sweep(config.Schema):
    key: str = pydantic.Field(min_length=1)
    values: list[Any] = pydantic.Field(min_length=1)


_SeedList = pydantic.conlist(pydantic.conint(ge=0, lt=2**62), min_length=1)


class _Campaign(config.Schema):
    name: str = ""
    description: str = ""
    scenarios: list[str] = pydantic.Field(min_length=1)
    seeds: _SeedList | _Seeds = _Seeds(count=1)  # type: ignore[valid-type]
    sweep: list[_Sweep] = []


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign (picklable: it travels to the workers).

    Attributes:
        index: position in the campaign (rows are ordered by it).
        scenario: the scenario as the campaign names it (the ``scenario`` column).
        scenario_ref: what :func:`faults.scenario.load_fault_scenario` is given (a built-in
            name or an absolute path).
        seed: the run's seed (simulation noise and the faults' random streams).
        sweep: ``(dotted key, value)`` of every sweep, in the campaign's order.
    """

    index: int
    scenario: str
    scenario_ref: str
    seed: int
    sweep: tuple[tuple[str, Any], ...] = ()

    def head(self) -> dict[str, Any]:
        row: dict[str, Any] = {"run": self.index, "scenario": self.scenario, "seed": self.seed}
        row.update({k: v for k, v in self.sweep})
        return row

    def group(self) -> str:
        """The summary group: the scenario and the sweep values."""
        return " ".join([self.scenario] + [f"{k}={json.dumps(v)}" for k, v in self.sweep])


@dataclass(frozen=True)
class RunResult:
    """What a worker returns: the result row and the sparse Stanford histograms per axis."""

    row: dict[str, Any]
    stanford: dict[str, list[tuple[int, int, int]]] = field(default_factory=dict)


@dataclass(frozen=True)
class Campaign:
    """A campaign file resolved (see the module docstring)."""

    name: str
    description: str
    source: str
    scenarios: tuple[tuple[str, str], ...]  #: (as named, reference to load)
    seeds: tuple[int, ...]
    sweeps: tuple[tuple[str, tuple[Any, ...]], ...] = ()

    def runs(self) -> list[RunSpec]:
        """Every run: scenario, then sweep combination, then seed."""
        keys = [k for k, _ in self.sweeps]
        combos = list(itertools.product(*[v for _, v in self.sweeps])) if self.sweeps else [()]
        out = []
        for (label, ref), combo, seed in itertools.product(self.scenarios, combos, self.seeds):
            out.append(RunSpec(len(out), label, ref, seed, tuple(zip(keys, combo))))
        return out


def load_campaign(name_or_path: str | Path) -> Campaign:
    """A built-in campaign (``faults/builtin/campaign/``) or a campaign TOML file.

    Raises:
        ConfigError: naming the file and key, for the campaign itself or for a scenario (with a
            sweep combination) that does not load.
    """
    source, table, folder = resolve("campaign", name_or_path)
    c = config.validate(_Campaign, source, table)
    if isinstance(c.seeds, list):
        seeds = tuple(c.seeds)
    else:
        seeds = tuple(range(c.seeds.first, c.seeds.first + c.seeds.count))
    if len(set(seeds)) != len(seeds):
        raise ConfigError(source, "seeds", "a seed is listed twice")
    keys = [s.key for s in c.sweep]
    for i, k in enumerate(keys):
        if k in keys[:i]:
            raise ConfigError(source, f"sweep[{i}].key", f"{k!r} is swept twice")
        if k in HEAD_COLUMNS + TAIL_COLUMNS or k == "seed":
            raise ConfigError(source, f"sweep[{i}].key", f"{k!r} cannot be swept (use seeds)")
    scenarios = []
    for i, name in enumerate(c.scenarios):
        ref = str(folder / name) if folder is not None and (folder / name).is_file() else name
        scenarios.append((name, ref))
    sweeps = tuple((s.key, tuple(s.values)) for s in c.sweep)
    campaign = Campaign(name=c.name or Path(str(name_or_path)).stem, description=c.description,
                        source=source, scenarios=tuple(scenarios), seeds=seeds, sweeps=sweeps)
    # every scenario with every sweep combination must load: errors now, not after an hour
    combos = list(itertools.product(*[v for _, v in sweeps])) if sweeps else [()]
    for i, (name, ref) in enumerate(scenarios):
        for combo in combos:
            try:
                load_fault_scenario(ref, dict(zip(keys, combo)))
            except ConfigError as exc:
                what = f"{name!r}" + (f" with {dict(zip(keys, combo))}" if combo else "")
                raise ConfigError(source, f"scenarios[{i}]", f"{what}: {exc}") from None
    return campaign


def _fault_seed(fault_seed: int, run_seed: int) -> int:
    """A fault's random stream for one run: from its own seed and the run's."""
    words = np.random.SeedSequence([int(fault_seed), int(run_seed)]).generate_state(2, np.uint32)
    return (int(words[0]) << 31) ^ int(words[1])


def run_scenario(fs: FaultScenario, seed: int) -> RunResult:
    """Simulate ``fs`` with ``seed``, apply its faults, run the integrity monitor, measure."""
    sc = fs.scenario.with_seed(seed)
    res = simulate(sc)
    ctx = context_for_simulation(res)
    faults = [replace(f, seed=_fault_seed(f.seed, seed)) for f in fs.faults]
    onset_ns = metrics.fault_onset_ns(res.records, faults, ctx)
    records = apply_faults(res.records, faults, ctx)
    cameras = {c.camera.name: c.camera for c in sc.cameras}
    monitor = IntegrityMonitor(fs.fusion, fs.integrity, sc.runway, res.metadata, cameras)
    outputs: list[Any] = []
    for rec in records:
        outputs.extend(monitor.push(rec))
    outputs.extend(monitor.finish())

    truth = {t.t_ns: t for t in res.truth}
    states = [o for o in outputs if isinstance(o, StateEstimate)]
    errors = metrics.state_errors(states, truth, np.asarray(sc.runway.frame.R_NtoR, float))
    epochs = metrics.epochs_from([o for o in outputs if isinstance(o, IntegrityStatus)],
                                 errors.by_time())
    events = [metrics.Event.of(o) for o in outputs if isinstance(o, IntegrityEvent)]
    row, hists = metrics.run_metrics(
        errors.distance_m, errors.err, errors.dp_N_m, epochs, events, onset_ns, ctx.t0_ns,
        onset_distance_m=None if onset_ns is None or ctx.distance_of is None else ctx.distance_of(onset_ns),
        faulted=metrics.faulted_sensors(faults),
        loss_only=bool(faults) and all(metrics.is_loss_fault(f) for f in faults))
    row["smoother_resets"] = sum(1 for o in outputs
                                 if isinstance(o, FilterEvent) and o.kind == "smoother_reset")
    row["duration_s"] = res.trajectory.duration_s
    return RunResult(row, hists)


def run_one(spec: RunSpec) -> RunResult:
    """The worker: one run, never raising (a failure is the row's ``error``)."""
    cpu0, wall0 = time.process_time(), time.perf_counter()
    row = spec.head()
    hists: dict[str, list[tuple[int, int, int]]] = {}
    try:
        fs = load_fault_scenario(spec.scenario_ref, dict(spec.sweep))
        result = run_scenario(fs, spec.seed)
        row.update(result.row)
        hists = result.stanford
        row["error"] = ""
    except Exception as exc:  # noqa: BLE001 - a failing run is a result, never the campaign's end
        log.warning("run %d (%s, seed %d) failed: %s: %s", spec.index, spec.scenario, spec.seed,
                    type(exc).__name__, exc)
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["cpu_s"] = time.process_time() - cpu0
    row["wall_s"] = time.perf_counter() - wall0
    return RunResult(row, hists)


def _failed(spec: RunSpec, why: str) -> RunResult:
    row = spec.head()
    row.update({"error": why, "cpu_s": None, "wall_s": None})
    return RunResult(row)


def _run_local(specs: Sequence[RunSpec], workers: int, progress: Progress | None) -> list[RunResult]:
    ctx = multiprocessing.get_context("spawn")  # no GTSAM / thread state inherited by fork
    results: dict[int, RunResult] = {}
    pool = concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    try:
        futures = {pool.submit(run_one, s): s for s in specs}
        for fut in concurrent.futures.as_completed(futures):
            spec = futures[fut]
            try:
                results[spec.index] = fut.result()
            except concurrent.futures.process.BrokenProcessPool as exc:
                results[spec.index] = _failed(spec, f"worker process died: {exc}")
            if progress is not None:
                progress(len(results), len(specs))
    except BaseException:  # interrupted: do not wait for the queued runs
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return [results[s.index] for s in specs]


def _run_dask(specs: Sequence[RunSpec], address: str, progress: Progress | None,
              timeout_s: float) -> list[RunResult]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise RunwaynavError("--dask needs the 'distributed' package "
                             "(pip install 'dask[distributed]')") from None
    try:
        client = Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise RunwaynavError(f"cannot connect to the Dask scheduler at {address!r}: {exc}") from None
    results: dict[int, RunResult] = {}
    with client:
        futures = {client.submit(run_one, s, pure=False): s for s in specs}
        for fut in as_completed(list(futures)):
            spec = futures[fut]
            try:
                results[spec.index] = fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: recorded, campaign goes on
                results[spec.index] = _failed(spec, f"{type(exc).__name__}: {exc}")
            if progress is not None:
                progress(len(results), len(specs))
    return [results[s.index] for s in specs]


def execute(specs: Sequence[RunSpec], workers: int = 1, dask_address: str | None = None,
            progress: Progress | None = None, dask_timeout_s: float = 15.0) -> list[RunResult]:
    """Run the specs: a local pool of ``workers`` processes, or the Dask cluster at
    ``dask_address`` (connection given up after ``dask_timeout_s``). Results are in the order
    of ``specs``."""
    if dask_address is not None:
        return _run_dask(specs, dask_address, progress, dask_timeout_s)
    if workers < 1:
        raise ConfigError("--workers", "", f"must be >= 1, got {workers}")
    return _run_local(specs, workers, progress)


# --- result table and summary ----------------------------------------------------------------
def columns(campaign: Campaign, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Column order: run, scenario, seed, the sweep keys, the metrics, error, cpu_s, wall_s."""
    head = list(HEAD_COLUMNS) + [k for k, _ in campaign.sweeps]
    middle: list[str] = []
    for r in rows:
        for k in r:
            if k not in head and k not in TAIL_COLUMNS and k not in middle:
                middle.append(k)
    return head + middle + list(TAIL_COLUMNS)


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return v


def write_table(path: Path, cols: Sequence[str], rows: Sequence[Mapping[str, Any]],
                fmt: str = "csv") -> Path:
    """``runs.csv`` or ``runs.parquet`` (needs pyarrow); list values are JSON text."""
    if fmt == "csv":
        import csv

        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow([_cell(r.get(c)) for c in cols])
        return path
    if fmt == "parquet":
        pa, pq = _pyarrow()
        data = {c: [_parquet_cell(r.get(c)) for r in rows] for c in cols}
        pq.write_table(pa.table(data), path)
        return path
    raise ConfigError("--format", "", f"must be one of {', '.join(FORMATS)}, got {fmt!r}")


def _parquet_cell(v: Any) -> Any:
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise RunwaynavError("--format parquet needs pyarrow (pip install pyarrow), "
                             "or use --format csv") from None
    return pa, pq


def check_format(fmt: str) -> None:
    """Fail before a campaign runs if its table cannot be written."""
    if fmt not in FORMATS:
        raise ConfigError("--format", "", f"must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "parquet":
        _pyarrow()


def _dist(values: Sequence[float]) -> dict[str, Any]:
    a = np.asarray([v for v in values if v is not None], float)
    if not len(a):
        return {"n": 0, "median": None, "p95": None, "max": None}
    return {"n": int(len(a)), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Aggregate metrics of rows of one group (see docs/faults.md, "Summary")."""
    ok = [r for r in rows if not r.get("error")]
    n = len(ok)
    faulted = [r for r in ok if r.get("faulted")]
    detectable = [r for r in faulted if not r.get("loss_only")]

    def total(key: str) -> int:
        return int(sum(int(r.get(key) or 0) for r in ok))

    avail = [r["availability"] for r in ok if r.get("availability") is not None]
    ratios = {ax: [r[f"max_ratio_{ax}"] for r in ok if r.get(f"max_ratio_{ax}") is not None]
              for ax in metrics.INTEGRITY_AXES}
    return {
        "runs": len(rows),
        "failed": len(rows) - n,
        "errors": sorted({str(r["error"]) for r in rows if r.get("error")})[:5],
        "approaches": n,
        "faulted_approaches": len(faulted),
        "alerts": total("alerts"),
        "false_alarms": total("false_alarms"),
        "false_alarms_per_approach": total("false_alarms") / n if n else None,
        "false_detections": total("false_detections"),
        "detected": sum(1 for r in faulted if r.get("detected")),
        "pre_excluded": sum(1 for r in faulted if r.get("pre_excluded")),
        "wrong_exclusions": total("wrong_exclusions"),
        "missed_detections": sum(1 for r in faulted if r.get("missed_detection")),
        "loss_only_approaches": sum(1 for r in faulted if r.get("loss_only")),
        "missed_detection_rate": (sum(1 for r in detectable if r.get("missed_detection"))
                                  / len(detectable) if detectable else None),
        "hmi_approaches": sum(1 for r in ok if r.get("hmi")),
        "hmi_epochs": total("hmi_epochs"),
        "hmi_al_epochs": total("hmi_al_epochs"),
        "epochs": total("epochs"),
        "availability": {"mean": float(np.mean(avail)) if avail else None,
                         "min": float(np.min(avail)) if avail else None},
        "max_ratio_h": max(ratios["h"]) if ratios["h"] else None,
        "max_ratio_v": max(ratios["v"]) if ratios["v"] else None,
        "stanford": {ax: {name: total(f"stanford_{ax}_{name}") for name in metrics.REGIONS}
                     for ax in metrics.INTEGRITY_AXES},
        "time_to_detect_s": _dist([r.get("time_to_detect_s") for r in faulted]),
        "time_to_exclude_s": _dist([r.get("time_to_exclude_s") for r in faulted]),
        "time_to_alert_s": _dist([r.get("time_to_alert_s") for r in faulted]),
        "no_false_alarm": total("false_alarms") == 0,
        "no_misleading_information": total("hmi_epochs") == 0,
        "bins": metrics.pool_bins(ok),
        "cpu_s_per_run": float(np.mean([r["cpu_s"] for r in ok])) if n else None,
    }


@dataclass
class CampaignResult:
    """A campaign's results: rows in run order, the groups' summaries, Stanford histograms."""

    campaign: Campaign
    specs: list[RunSpec]
    rows: list[dict[str, Any]]
    columns: list[str]
    groups: dict[str, dict[str, Any]]
    stanford: dict[str, dict[str, np.ndarray]]
    executor: str
    wall_s: float

    def summary(self) -> dict[str, Any]:
        c = self.campaign
        return {
            "campaign": {"name": c.name, "description": c.description, "source": c.source,
                         "runs": len(self.rows),
                         "failed": sum(1 for r in self.rows if r.get("error")),
                         "executor": self.executor, "wall_s": self.wall_s,
                         "runs_per_min": (60.0 * len(self.rows) / self.wall_s
                                          if self.wall_s > 0 else None)},
            "groups": self.groups,
        }


def run_campaign(campaign: Campaign, workers: int = 1, dask_address: str | None = None,
                 progress: Progress | None = None, limit: int | None = None,
                 dask_timeout_s: float = 15.0) -> CampaignResult:
    """Run every run of ``campaign`` (or the first ``limit``) and aggregate."""
    specs = campaign.runs()
    if limit is not None:
        if limit < 1:
            raise ConfigError("--limit", "", f"must be >= 1, got {limit}")
        specs = specs[:limit]
    t0 = time.perf_counter()
    results = execute(specs, workers=workers, dask_address=dask_address, progress=progress,
                      dask_timeout_s=dask_timeout_s)
    wall = time.perf_counter() - t0
    rows = [r.row for r in results]
    by_group: dict[str, list[int]] = {}
    for k, s in enumerate(specs):
        by_group.setdefault(s.group(), []).append(k)
    groups: dict[str, dict[str, Any]] = {}
    stanford: dict[str, dict[str, np.ndarray]] = {}
    for g, idx in by_group.items():
        spec = specs[idx[0]]
        groups[g] = {"scenario": spec.scenario, "sweep": {k: v for k, v in spec.sweep},
                     **summarise([rows[k] for k in idx])}
        stanford[g] = {ax: metrics.dense_histogram(itertools.chain.from_iterable(
            results[k].stanford.get(ax, []) for k in idx)) for ax in metrics.INTEGRITY_AXES}
    executor = f"dask {dask_address}" if dask_address else f"local process pool ({workers} workers)"
    return CampaignResult(campaign, list(specs), rows, columns(campaign, rows), groups, stanford,
                          executor, wall)


def write_results(result: CampaignResult, out_dir: str | Path, fmt: str = "csv",
                  plots: bool = True) -> dict[str, Path]:
    """``runs.csv`` / ``runs.parquet``, ``summary.json``, ``stanford.npz`` and ``plots/*.png``
    in ``out_dir``; returns what was written by name."""
    check_format(fmt)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {"table": write_table(out / f"runs.{fmt}", result.columns, result.rows, fmt)}
    summary = out / "summary.json"
    summary.write_text(json.dumps(_json_ready(result.summary()), indent=2) + "\n")
    written["summary"] = summary
    npz = out / "stanford.npz"
    arrays = {"edges_m": metrics.STANFORD_EDGES_M}
    for k, g in enumerate(result.stanford):
        for ax, h in result.stanford[g].items():
            arrays[f"group{k}_{ax}"] = h
    np.savez_compressed(npz, groups=np.array(list(result.stanford)), **arrays)
    written["stanford"] = npz
    if plots:
        from faults import plots as plotting

        for name, path in plotting.campaign_plots(result, out / "plots").items():
            written[f"plot:{name}"] = path
    return written


def _json_ready(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _json_ready(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_ready(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v
