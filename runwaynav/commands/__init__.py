"""One module per ``runwaynav`` sub-command; each defines ``register(subparsers)``.

A command's handler takes the parsed ``argparse.Namespace`` and returns the exit status. To add
a command, add its module here and its name to :data:`COMMANDS`.
"""
from __future__ import annotations

import sys

#: modules of this package, in the order ``runwaynav --help`` lists them
COMMANDS: tuple[str, ...] = (
    "demo", "simulate", "inspect", "list", "render", "detect", "evaluate_vision", "replay",
    "analyze", "experiment", "live", "vision_sensor",
)


def progress_bar():
    """A rich progress bar on stderr (silent when stderr is not a terminal)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description:<18}"), BarColumn(), TimeElapsedColumn(),
                    transient=True, disable=not sys.stderr.isatty())
