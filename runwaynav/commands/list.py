"""``runwaynav list``: the built-in scenarios, runways, markers, cameras, aircraft, fault
scenarios and campaigns."""
from __future__ import annotations

import argparse


def register(sub) -> None:
    ls = sub.add_parser("list", help="list the built-in scenarios, runways, cameras, ...")
    ls.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from datasets.config import builtin_names
    from faults.scenario import builtin_names as fault_builtin_names

    for kind in ("scenario", "runway", "marker", "camera", "aircraft"):
        print(f"{kind + 's':<10} {', '.join(builtin_names(kind))}")
    # fault scenarios (an approach + faults + filter settings) and experiment campaigns
    print(f"{'faults':<10} {', '.join(fault_builtin_names('scenario'))}")
    print(f"{'campaigns':<10} {', '.join(fault_builtin_names('campaign'))}")
    return 0
