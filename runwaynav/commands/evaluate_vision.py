"""``runwaynav evaluate-vision``: the detector on a rendered approach (seed 000 Table 1 layout)."""
from __future__ import annotations

import argparse


def register(sub) -> None:
    e = sub.add_parser("evaluate-vision",
                       help="render a scenario's approach, detect the marker on every frame and "
                            "print bias / std per distance bin (seed 000 Table 1)")
    e.add_argument("--scenario", required=True, help="built-in scenario name or TOML file")
    e.add_argument("--seed", type=int, default=None, help="override the scenario's seed (>= 0)")
    e.add_argument("--approaches", type=int, default=1, metavar="N",
                   help="fly N approaches (seeds SEED, SEED+1, ...: each its own ground texture, "
                        "paint wear and noise) and pool them per bin, as the seed's Table 1 "
                        "averages 4 approaches (default 1)")
    e.add_argument("--workers", type=int, default=1,
                   help="processes for --approaches (default 1)")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.add_argument("--max-distance-m", type=float, default=800.0,
                   help="skip frames farther than this from the threshold (default 800)")
    e.add_argument("--runway-free", type=int, default=20,
                   help="extra frames without the runway, for false detections (default 20)")
    e.add_argument("--every", type=int, default=1,
                   help="evaluate every N-th frame (default 1: all)")
    e.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    import math

    from datasets.errors import ConfigError
    from datasets.scenario import load_scenario
    from runwaynav.commands import progress_bar
    from vision.evaluation import evaluate_approaches, format_table, pooled_summary

    if args.seed is not None and args.seed < 0:
        raise ConfigError("--seed", "", f"must be >= 0, got {args.seed}")
    if not (math.isfinite(args.max_distance_m) and args.max_distance_m > 0):
        raise ConfigError("--max-distance-m", "", f"must be positive, got {args.max_distance_m}")
    if args.runway_free < 0:
        raise ConfigError("--runway-free", "", f"must be >= 0, got {args.runway_free}")
    if args.every < 1:
        raise ConfigError("--every", "", f"must be >= 1, got {args.every}")
    if not 1 <= args.approaches <= 1000:
        raise ConfigError("--approaches", "", f"must be 1 to 1000, got {args.approaches}")
    if args.workers < 1:
        raise ConfigError("--workers", "", f"must be >= 1, got {args.workers}")
    scenario = load_scenario(args.scenario)
    if not scenario.cameras:
        raise ConfigError(scenario.source, "camera", "evaluate-vision needs a [[camera]]")
    first = scenario.seed if args.seed is None else args.seed
    seeds = list(range(first, first + args.approaches))
    with progress_bar() as bar:
        task = bar.add_task("approaches", total=len(seeds))
        evaluations = evaluate_approaches(
            scenario, seeds, workers=args.workers,
            progress=lambda done, n: bar.update(task, completed=done),
            max_distance_m=args.max_distance_m, runway_free=args.runway_free, every=args.every)
    # one approach: its own summary (no "approaches" list); several: pooled per bin
    summary = evaluations[0].summary() if len(seeds) == 1 else pooled_summary(evaluations, seeds)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
        return 0
    many = f", {len(seeds)} approaches (seeds {seeds[0]}-{seeds[-1]}) pooled" if len(seeds) > 1 \
        else f", seed {first}"
    print(f"scenario {scenario.name}, camera {scenario.cameras[0].camera.name}{many}, "
          f"{summary['frames']} frames")
    print(format_table(summary))
    for a in summary.get("approaches", ()):
        alt = " ".join(f"{_v(b['altitude_m']['bias'], '+.3f')}/{_v(b['altitude_m']['std'], '.3f')}"
                       for b in a["bins"])
        print(f"  seed {a['seed']}: continuous from {_m(a['continuous_from_m'])}, first "
              f"{_m(a['first_detection_m'])}, {a['false_detections']} false; altitude bias/std "
              f"per bin {alt}")
    return 0


def _m(v) -> str:
    return "-" if v is None else f"{v:.1f} m"


def _v(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)
