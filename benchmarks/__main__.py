"""Run the benchmarks: ``python -m benchmarks`` (all) or ``python -m benchmarks simulate``."""
from __future__ import annotations

import importlib
import sys

BENCHMARKS = {
    "simulate": "benchmarks.bench_simulate",
    "render": "benchmarks.bench_render",
    "vision": "benchmarks.bench_vision",
    "fusion": "benchmarks.bench_fusion",
    "fusion_soak": "benchmarks.bench_fusion_soak",
    "campaign": "benchmarks.bench_campaign",
    "replay_log": "benchmarks.bench_replay_log",
    "camera": "benchmarks.bench_camera",
    "live": "benchmarks.bench_live",
}


def main(argv: list[str]) -> int:
    names = argv or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"unknown benchmark(s): {', '.join(unknown)}; known: {', '.join(BENCHMARKS)}")
        return 2
    for name in names:
        importlib.import_module(BENCHMARKS[name]).main()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
