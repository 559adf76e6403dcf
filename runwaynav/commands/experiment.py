"""``runwaynav experiment``: run a campaign of faulted approaches and write its results.

    runwaynav experiment CAMPAIGN --out DIR [--workers N] [--dask ADDRESS]
                         [--format csv|parquet] [--limit N] [--no-plots]

``CAMPAIGN`` is a built-in campaign (``nominal``, ``gnss-failure``) or a campaign TOML file
(``docs/faults.md``). Runs go to a local pool of ``--workers`` processes (default 1), or to the
Dask distributed scheduler at ``--dask`` (``tcp://host:8786``). ``DIR`` receives ``runs.csv``
(or ``runs.parquet``, which needs pyarrow), ``summary.json``, ``stanford.npz`` and
``plots/*.png``. A run that fails is a row with its ``error``; the campaign goes on.
"""
from __future__ import annotations

import argparse


def register(sub) -> None:
    e = sub.add_parser("experiment",
                       help="run a campaign of faulted approaches (scenarios x seeds x sweeps)")
    e.add_argument("campaign", help="built-in campaign name or campaign .toml")
    e.add_argument("--out", required=True, help="output folder")
    e.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    e.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="run on the Dask distributed scheduler at ADDRESS instead")
    e.add_argument("--format", choices=("csv", "parquet"), default="csv", help="result table format")
    e.add_argument("--limit", type=int, default=None, metavar="N",
                   help="run only the first N runs (a cost estimate)")
    e.add_argument("--no-plots", action="store_true", help="skip the figures")
    e.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from datasets.errors import ConfigError
    from faults.experiment import check_format, load_campaign, run_campaign, write_results
    from runwaynav.commands import progress_bar

    if args.workers < 1:
        raise ConfigError("--workers", "", f"must be >= 1, got {args.workers}")
    if args.limit is not None and args.limit < 1:
        raise ConfigError("--limit", "", f"must be >= 1, got {args.limit}")
    check_format(args.format)
    campaign = load_campaign(args.campaign)
    total = len(campaign.runs()) if args.limit is None else min(args.limit, len(campaign.runs()))
    where = f"Dask at {args.dask}" if args.dask else f"{args.workers} local worker(s)"
    print(f"campaign {campaign.name}: {total} runs on {where}")
    with progress_bar() as bar:
        task = bar.add_task("approaches", total=total)
        result = run_campaign(campaign, workers=args.workers, dask_address=args.dask,
                              progress=lambda done, n: bar.update(task, completed=done),
                              limit=args.limit)
    written = write_results(result, args.out, fmt=args.format, plots=not args.no_plots)
    s = result.summary()["campaign"]
    print(f"  {s['runs']} runs ({s['failed']} failed) in {s['wall_s']:.1f} s, "
          f"{s['runs_per_min'] or 0:.1f} runs/min")
    for g, v in result.groups.items():
        tta = v["time_to_alert_s"]["median"]
        ttd = v["time_to_detect_s"]["median"]
        avail = v["availability"]["mean"]
        print(f"  {g}: {v['approaches']} approaches, false alarms {v['false_alarms']}, "
              f"missed detections {v['missed_detections']}/{v['faulted_approaches']}, "
              f"HMI epochs {v['hmi_epochs']}, availability "
              f"{'-' if avail is None else f'{avail:.3f}'}, median time to detect "
              f"{'-' if ttd is None else f'{ttd:.2f} s'}, to alert {'-' if tta is None else f'{tta:.2f} s'}")
        for err in v["errors"]:
            print(f"    failed: {err}")
    print(f"  -> {written['table']}, {written['summary']}, "
          f"{sum(1 for k in written if k.startswith('plot:'))} plots in {args.out}/plots")
    return 0
