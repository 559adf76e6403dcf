"""Campaign throughput with 1 and 2 local worker processes.

Figures: runs per minute (wall clock, pool start-up included) of the same ``RUNS`` approaches of
the built-in ``nominal`` fault scenario (900 m to 50 m, integrity monitor on) with a pool of 1
and of 2 worker processes, the ratio (2 workers / 1 worker; 2.0 is perfect scaling on two free
cores), the mean process CPU time per run inside the workers, and the pool efficiency
``sum(worker CPU) / (wall x workers)`` (below 1 when the cores are shared or idle).
"""
from __future__ import annotations

import time

from faults.experiment import Campaign, run_campaign

RUNS = 6


def _measure(workers: int) -> tuple[float, float, float]:
    campaign = Campaign(name="bench", description="", source="benchmarks.bench_campaign",
                        scenarios=(("nominal", "nominal"),), seeds=tuple(range(RUNS)))
    t = time.perf_counter()
    result = run_campaign(campaign, workers=workers)
    wall = time.perf_counter() - t
    failed = [r["error"] for r in result.rows if r.get("error")]
    if failed:
        raise RuntimeError(f"benchmark runs failed: {failed[:2]}")
    cpu = sum(float(r["cpu_s"]) for r in result.rows)
    return 60.0 * RUNS / wall, cpu / RUNS, cpu / (wall * workers)


def main() -> None:
    one = _measure(1)
    two = _measure(2)
    print(f"benchmark campaign: {RUNS} runs of the built-in 'nominal' scenario per pool")
    for workers, (rate, cpu, eff) in ((1, one), (2, two)):
        print(f"  {workers} worker(s): {rate:6.2f} runs/min   {cpu:6.2f} s CPU per run   "
              f"efficiency {eff:.2f}")
    print(f"  ratio 2 workers / 1 worker: {two[0] / one[0]:.2f} (2.0: perfect scaling)")


if __name__ == "__main__":
    main()
