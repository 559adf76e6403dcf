"""Campaign figures (matplotlib, Agg canvas: no display, no pyplot state).

* ``errors_<group>.png``: errors per distance bin in the seed's Table 1 layout (rows: bias and
  standard deviation of each axis, columns: the distance bins), pooled over the group's runs;
* ``stanford_<group>_h.png`` / ``_v.png``: Stanford integrity diagrams — 2-D histogram of the
  protection level against the actual error of every epoch (log colour scale), the diagonal
  ``PL = error``, the alert limit, and the epoch count of each region;
* ``time_to_alert.png``, ``detection_time.png``: distributions, per group, of the time from the
  fault onset to the first alert, and to the first detection / exclusion.
"""
from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from faults import metrics

_TABLE_ROWS = (("altitude_m", "altitude [m]"), ("lateral_m", "lateral [m]"),
               ("longitudinal_m", "longitudinal [m]"), ("yaw_deg", "yaw [deg]"),
               ("pitch_deg", "pitch [deg]"), ("roll_deg", "roll [deg]"))
#: cells across a Stanford diagram as drawn (the histogram grid is summed in blocks)
DISPLAY_CELLS = 100
_AXIS_NAMES = {"h": ("horizontal", "HPL", "HAL"), "v": ("vertical", "VPL", "VAL")}


def _fmt(v: float | None, nd: int = 3) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def error_table_figure(bins: Sequence[Mapping[str, Any]], title: str) -> Figure:
    """The seed's Table 1 layout of pooled errors per bin (``faults.metrics.pool_bins``)."""
    cols = [f"{int(b['bin_m'][0])}-{int(b['bin_m'][1])} m" for b in bins]
    cells, labels = [], []
    for key, label in _TABLE_ROWS:
        for stat in ("bias", "std"):
            labels.append(f"{label} {stat}")
            cells.append([_fmt((b.get(key) or {}).get(stat), 4) for b in bins])
    labels.append("samples")
    cells.append([str(b.get("samples", 0)) for b in bins])
    fig = Figure(figsize=(2.0 + 1.2 * len(cols), 0.32 * len(labels) + 1.0))
    ax = fig.add_subplot()
    ax.axis("off")
    table = ax.table(cellText=cells, rowLabels=labels, colLabels=cols, loc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(8)
    table.scale(1.0, 1.2)
    ax.set_title(f"errors of the current state per distance from the threshold\n{title}", fontsize=9)
    fig.tight_layout()
    return fig


def stanford_figure(hist: np.ndarray, alert_limit_m: float | None, axis: str, title: str,
                    counts: Mapping[str, int] | None = None) -> Figure:
    """Stanford diagram of one axis (``"h"`` or ``"v"``): ``hist[i_error, i_pl]`` on
    :data:`faults.metrics.STANFORD_EDGES_M`."""
    name, pl_name, al_name = _AXIS_NAMES[axis]
    edges = metrics.STANFORD_EDGES_M
    fig = Figure(figsize=(6.4, 5.4))
    ax = fig.add_subplot()
    top = float(edges[-1])
    if hist.sum() > 0:
        i, j = np.nonzero(hist)
        top = float(min(edges[-1], max(edges[i.max() + 1], edges[j.max() + 1],
                                       1.3 * (alert_limit_m or 0.0))))
        # display cells: the grid's cells summed in blocks, about DISPLAY_CELLS across the plot
        m = int(np.searchsorted(edges, top - 1e-9, side="right"))
        k = max(1, int(math.ceil(m / DISPLAY_CELLS)))
        m = min(len(edges) - 1, int(math.ceil(m / k)) * k)
        shown = hist[:m, :m].reshape(m // k, k, m // k, k).sum(axis=(1, 3))
        mesh = ax.pcolormesh(edges[:m + 1:k], edges[:m + 1:k], np.ma.masked_equal(shown.T, 0),
                             norm=LogNorm(vmin=1), cmap="viridis", shading="flat")
        fig.colorbar(mesh, ax=ax, label=f"epochs per {edges[k] - edges[0]:.1f} m cell")
    else:
        ax.text(0.5, 0.5, "no integrity epochs", transform=ax.transAxes, ha="center")
    ax.plot([0, top], [0, top], "k-", lw=1)
    if alert_limit_m is not None and math.isfinite(alert_limit_m):
        ax.axvline(alert_limit_m, color="r", lw=1)
        ax.axhline(alert_limit_m, color="r", lw=1)
        ax.text(alert_limit_m, 0.95 * top, f" {al_name} {alert_limit_m:g} m", color="r", fontsize=8)
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel(f"{name} position error [m]")
    ax.set_ylabel(f"{pl_name} [m]")
    if counts:
        text = "\n".join(f"{k}: {v}" for k, v in counts.items())
        ax.text(0.98, 0.02, text, transform=ax.transAxes, ha="right", va="bottom", fontsize=8,
                bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.7"})
    ax.set_title(f"Stanford diagram, {name}\n{title}", fontsize=9)
    fig.tight_layout()
    return fig


def time_histogram_figure(samples: Mapping[str, Sequence[float]], title: str, xlabel: str) -> Figure:
    """Histograms of times (s) per group, on shared bins; groups without samples are listed."""
    fig = Figure(figsize=(7.0, 4.2))
    ax = fig.add_subplot()
    data = {g: np.asarray([v for v in s if v is not None], float) for g, s in samples.items()}
    have = {g: a for g, a in data.items() if len(a)}
    if have:
        hi = max(float(a.max()) for a in have.values())
        bins = np.linspace(0.0, max(hi * 1.05, 1e-3), 30)
        for g, a in have.items():
            ax.hist(a, bins=bins, alpha=0.6, label=f"{g} (n={len(a)}, median {np.median(a):.2f} s)")
        ax.legend(fontsize=7)
    none = [g for g in data if g not in have]
    if none:
        ax.text(0.02, 0.98, "none in: " + ", ".join(none)[:300], transform=ax.transAxes,
                va="top", fontsize=7, wrap=True)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("approaches")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def _slug(text: str, taken: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_")[:80] or "group"
    slug, k = base, 1
    while slug in taken:
        k += 1
        slug = f"{base}_{k}"
    taken.add(slug)
    return slug


def campaign_plots(result: Any, out_dir: Path) -> dict[str, Path]:
    """Every figure of a :class:`faults.experiment.CampaignResult`; returns name -> path."""
    out_dir = Path(out_dir)
    written: dict[str, Path] = {}
    taken: set[str] = set()
    by_group: dict[str, list[dict[str, Any]]] = {}
    for spec, row in zip(result.specs, result.rows):
        by_group.setdefault(spec.group(), []).append(row)
    for g, summary in result.groups.items():
        slug = _slug(g, taken)
        title = f"{g}: {summary['approaches']} approaches"
        written[f"errors_{slug}"] = save(error_table_figure(summary["bins"], title),
                                         out_dir / f"errors_{slug}.png")
        rows = [r for r in by_group.get(g, []) if not r.get("error")]
        for ax in metrics.INTEGRITY_AXES:
            key = "hal_m" if ax == "h" else "val_m"
            limits = [r[key] for r in rows if r.get(key) is not None]
            fig = stanford_figure(result.stanford[g][ax], max(limits) if limits else None, ax,
                                  title, summary["stanford"][ax])
            written[f"stanford_{slug}_{ax}"] = save(fig, out_dir / f"stanford_{slug}_{ax}.png")
    tta = {g: [r.get("time_to_alert_s") for r in rows] for g, rows in by_group.items()}
    written["time_to_alert"] = save(
        time_histogram_figure(tta, "time from the fault onset to the first alert", "time to alert [s]"),
        out_dir / "time_to_alert.png")
    det: dict[str, list[float]] = {}
    for g, rows in by_group.items():
        det[f"{g} detect"] = [r.get("time_to_detect_s") for r in rows]
        det[f"{g} exclude"] = [r.get("time_to_exclude_s") for r in rows]
    written["detection_time"] = save(
        time_histogram_figure(det, "time from the fault onset to the first detection / exclusion",
                              "time [s]"),
        out_dir / "detection_time.png")
    return written
