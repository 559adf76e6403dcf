"""The HTML report of ``runwaynav analyze``: one self-contained page, plots as embedded PNGs.

Sections (ids in brackets, ``docs/analyze.md`` explains each): summary [summary], agreement
with the autopilot [agreement], streams and warnings [streams], trajectory [trajectory],
differences over time [differences], sensors: innovations, test ratios and rejections
[sensors], camera video [video] (with ``--video``: clock [video-clock], vision errors per
distance bin [vision-table], detection overlays [overlays]), integrity [integrity], faults
[faults] (with ``--faults``), filter events [events], log defaults [metadata].

Every number printed comes from the analysis summary (``summary.json``) and is formatted with
:func:`fmt` (two decimals), so the page and the JSON agree digit for digit.
"""
from __future__ import annotations

import base64
import html
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

_CSS = """
body { font-family: sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; border-bottom: 1px solid #ccc; margin-top: 2em; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th { background: #f3f3f3; } td.l, th.l { text-align: left; }
.warn { color: #a40; } img { max-width: 100%; }
"""


def fmt(value: Any) -> str:
    """A number as the report prints it (two decimals; ``-`` for missing)."""
    if value is None:
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    v = float(value)
    return "-" if not np.isfinite(v) else f"{v:.2f}"


def _e(text: Any) -> str:
    return html.escape(str(text))


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], left: int = 1) -> str:
    def cell(tag: str, i: int, v: Any) -> str:
        cls = ' class="l"' if i < left else ""
        text = v if isinstance(v, str) else fmt(v)
        return f"<{tag}{cls}>{_e(text)}</{tag}>"

    head = "".join(cell("th", i, h) for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(cell("td", i, v) for i, v in enumerate(r)) + "</tr>"
                   for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img alt="plot" src="data:image/png;base64,{data}">'


def _figure(rows: int = 1, cols: int = 1, height: float = 3.2):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=(10, height * rows), squeeze=False)
    return fig, axes


# --------------------------------------------------------------------------------------------
# sections
# --------------------------------------------------------------------------------------------
def _summary(s: Mapping[str, Any]) -> str:
    rows = [("log", s["log"]), ("format", s.get("format", "")),
            ("duration (IMU span), s", fmt(s.get("duration_s"))),
            ("read to its end", "no (damaged: partial analysis)" if s.get("partial") else "yes"),
            ("rig", s.get("rig", "")),
            ("IMU rate, Hz", fmt(s.get("imu_rate_hz"))),
            ("state propagation", "yes" if s.get("propagation") else "no: IMU missing or too slow"),
            ("reference (autopilot estimate, or truth)", s.get("reference") or "none in the log"),
            ("comparison window, s", " to ".join(fmt(x) for x in s.get("window_s", []))),
            ("first IMU sample at full scale, s", fmt(s.get("first_imu_saturation_s")))]
    for est, f in s.get("realtime_factor", {}).items():
        rows.append((f"real-time factor, {est} (log duration / process CPU)", fmt(f)))
    return '<h2 id="summary">Summary</h2>' + _table(("item", "value"), rows, left=2)


def _agreement(s: Mapping[str, Any]) -> str:
    out = ['<h2 id="agreement">Agreement</h2>',
           "<p>Position differences (estimate minus reference) at the reference's times, in the "
           "local frame N; horizontal: norm of north/east, vertical: up. <b>window</b>: from our "
           "initialisation to the end of the log or to the first IMU sample at full scale; "
           "<b>whole log</b>: every time both exist.</p>"]
    rows = []
    for name, a in s.get("agreement", {}).items():
        for span in ("window", "whole_log"):
            if span not in a:
                continue
            h, v = a[span]["horizontal_m"], a[span]["vertical_m"]
            rows.append((name, span.replace("_", " "), h["n"], h["median"], h["p95"], h["max"],
                         v["median"], v["p95"], v["max"]))
    ref = s.get("reference")
    ours = s.get("agreement", {}).get(f"ours (graph) - {ref}") if ref else None
    if ours and ours["window"]["horizontal_m"]["n"]:
        h, v = ours["window"]["horizontal_m"], ours["window"]["vertical_m"]
        out.append(f'<p id="bound"><b>Measured bound on this log:</b> over the comparison window '
                   f"our position agrees with {_e(ref)} within {fmt(h['p95'])} m (p95) / "
                   f"{fmt(h['max'])} m (max) horizontally and {fmt(v['p95'])} m / {fmt(v['max'])} m "
                   f"vertically ({h['n']} samples).</p>")
    if rows:
        out.append(_table(("pair", "span", "samples", "horizontal median, m", "p95", "max",
                           "vertical median, m", "p95", "max"), rows, left=2))
    else:
        out.append("<p>No reference to compare with (the log has no autopilot position estimate "
                   "that can be placed in the local frame).</p>")
    return "".join(out)


def _streams(s: Mapping[str, Any]) -> str:
    out = ['<h2 id="streams">Streams and warnings</h2>']
    if s.get("warnings"):
        out.append("<ul>" + "".join(f'<li class="warn">{_e(w)}</li>' for w in s["warnings"])
                   + "</ul>")
    if s.get("notes"):
        out.append("<ul>" + "".join(f"<li>{_e(n)}</li>" for n in s["notes"]) + "</ul>")
    streams = s.get("streams") or {}
    if streams:
        out.append(_table(("stream", "messages", "rate, Hz", "used"),
                          [(k, v["count"], v["rate_hz"], "yes" if v["used"] else "no")
                           for k, v in streams.items()]))
    return "".join(out)


def _trajectory(an) -> str:
    tracks = an.tracks
    if not tracks:
        return '<h2 id="trajectory">Trajectory</h2><p>No positions.</p>'
    fig, ax = _figure(1, 2, height=4.2)
    style = {"GNSS": dict(ls="none", marker=".", ms=2, color="0.5")}
    for name, tr in tracks.items():
        if name.startswith("AHR2") or not len(tr):
            continue
        kw = style.get(name, dict(lw=1))
        ax[0, 0].plot(tr.p_inN_m[:, 1], tr.p_inN_m[:, 0], label=name, **kw)
        ax[0, 1].plot(tr.t_s, -tr.p_inN_m[:, 2], label=name, **kw)
    ax[0, 0].set_xlabel("east, m"), ax[0, 0].set_ylabel("north, m")
    ax[0, 0].set_aspect("equal", adjustable="datalim"), ax[0, 0].set_title("top view (N frame)")
    ax[0, 1].set_xlabel("time, s"), ax[0, 1].set_ylabel("height above the N origin, m")
    ax[0, 1].set_title("height")
    ax[0, 1].legend(fontsize=7)
    _mark_window(ax[0, 1], an.summary)
    return ('<h2 id="trajectory">Trajectory</h2><p>Our estimate, the EKF baseline, the '
            "autopilot's estimates and the raw GNSS fixes in the local frame N.</p>" + _png(fig))


def _mark_window(ax, s: Mapping[str, Any]) -> None:
    t = s.get("first_imu_saturation_s")
    if t is not None:
        ax.axvline(t, color="r", ls=":", lw=1)


def _differences(an) -> str:
    if not an.diffs:
        return '<h2 id="differences">Differences over time</h2><p>Nothing to compare.</p>'
    fig, ax = _figure(2, 1)
    for name, d in an.diffs.items():
        kw = dict(lw=0.8) if "GNSS" not in name else dict(lw=0.5, alpha=0.6)
        ax[0, 0].plot(d.t_s, d.horizontal_m, label=name, **kw)
        ax[1, 0].plot(d.t_s, d.vertical_m, label=name, **kw)
    ax[0, 0].set_ylabel("horizontal, m"), ax[1, 0].set_ylabel("vertical (up), m")
    ax[1, 0].set_xlabel("time, s"), ax[0, 0].legend(fontsize=7)
    for a in ax[:, 0]:
        _mark_window(a, an.summary)
        a.grid(alpha=0.3)
    w = an.summary.get("window_s")
    if w:
        ax[0, 0].set_xlim(w[0] - 5, w[1] + 5)
        ax[1, 0].set_xlim(w[0] - 5, w[1] + 5)
        for a in ax[:, 0]:
            _autoscale_within(a, w)
    return ('<h2 id="differences">Differences over time</h2><p>Estimate minus reference; the '
            "red dotted line is the first IMU sample at full scale.</p>" + _png(fig))


def _autoscale_within(ax, window: Sequence[float]) -> None:
    lo, hi = None, None
    for line in ax.get_lines():
        x, y = np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)
        if x.size < 2:
            continue
        sel = (x >= window[0]) & (x <= window[1]) & np.isfinite(y)
        if sel.any():
            lo = min(lo if lo is not None else np.inf, float(y[sel].min()))
            hi = max(hi if hi is not None else -np.inf, float(y[sel].max()))
    if lo is not None and hi is not None and hi > lo:
        pad = 0.05 * (hi - lo)
        ax.set_ylim(lo - pad, hi + pad)


def _sensors(an) -> str:
    out = ['<h2 id="sensors">Sensors: innovations, test ratios, rejections</h2>']
    meas = an.summary.get("measurements", {})
    rows = []
    for est, per in meas.items():
        for sensor, m in per.items():
            rej = ", ".join(f"{r} {n}" for r, n in sorted(m["rejected"].items())) or "none"
            rows.append((est, sensor, m["fused"], sum(m["rejected"].values()), rej))
    if rows:
        out.append(_table(("estimator", "sensor", "fused", "rejected", "rejected by reason"), rows,
                          left=2))
    aids = an.aids
    if aids:
        fig, ax = _figure(len(aids), 2, height=2.2)
        for i, (sensor, d) in enumerate(aids.items()):
            fused = d["fused"].astype(bool)
            r = np.where(np.isfinite(d["ratio"]), d["ratio"], np.nan)
            ax[i, 0].semilogy(d["t_s"][fused], np.maximum(r[fused], 1e-4), ".", ms=2, label="fused")
            ax[i, 0].semilogy(d["t_s"][~fused], np.maximum(r[~fused], 1e-4), "rx", ms=3,
                              label="rejected")
            ax[i, 0].axhline(1.0, color="k", lw=0.7, ls="--")
            ax[i, 0].set_ylabel(f"{sensor}\ntest ratio", fontsize=8)
            ax[i, 1].plot(d["t_s"], d["innovation"], lw=0.6)
            ax[i, 1].set_ylabel("|innovation|", fontsize=8)
            for a in ax[i]:
                _mark_window(a, an.summary)
        ax[0, 0].legend(fontsize=7)
        ax[-1, 0].set_xlabel("time, s"), ax[-1, 1].set_xlabel("time, s")
        out.append("<p>Our filter: test ratio (normalised innovation squared over the gate; above "
                   "the dashed line: rejected) and innovation norm per fusion attempt.</p>"
                   + _png(fig))
    return "".join(out)


_VISION_ROWS = (("altitude_m", "altitude [m]"), ("lateral_m", "lateral [m]"),
                ("longitudinal_m", "longitudinal [m]"), ("yaw_deg", "yaw [deg]"),
                ("pitch_deg", "pitch [deg]"), ("roll_deg", "roll [deg]"))


def _video(an) -> str:
    v = an.summary.get("video")
    if not v:
        return ""
    c = v["clock"]
    out = ['<h2 id="video">Camera video</h2>',
           f"<p>{_e(v['source'])}: camera {_e(v['camera'])}, marker {_e(v['marker'])}. Each frame "
           "is put on the log's clock, run through the marker detector, and each detection fused "
           f"as a vision fix at its capture time, arriving {fmt(v['fix_latency_ms'])} ms later "
           "(modelled; the detector's measured time is below).</p>"]
    nd = ", ".join(f"{r} {n}" for r, n in sorted(v["not_detected"].items())) or "none"
    out.append(_table(("item", "value"), [
        ("frames", v["frames"]), ("processed", v["processed"]), ("detected", v["detected"]),
        ("fused (ours)", v.get("fused", 0)), ("not detected, by reason", nd),
        ("detector time p50 / p99, ms", f"{fmt(v['detect_ms']['p50'])} / {fmt(v['detect_ms']['p99'])}"),
        ("frames on the log's clock, s", " to ".join(fmt(x) for x in v["frames_span_s"]))], left=2))
    out.append('<h3 id="video-clock">Frame clock</h3>')
    rows = [("clock", c["mode"]), ("how", c["note"]),
            ("offset (log time - frame time at frame time 0), ms", c["offset_ms"]),
            ("offset uncertainty (1 sigma), ms", c["offset_sigma_ms"]),
            ("drift, ppm", c["drift_ppm"]), ("residual RMS, ms", c["residual_rms_ms"]),
            ("camera triggers in the log", c["triggers_in_log"]),
            ("trigger pairs used", c["pairs_used"]), ("trigger pairs rejected", c["pairs_rejected"])]
    pr = c.get("pairing")
    if pr:
        if c["mode"] != "camera_trigger":
            rows.append(("trigger estimate of the offset, ms", pr["offset_ms"]))
            rows.append(("trigger estimate uncertainty, ms", pr["offset_sigma_ms"]))
            rows.append(("trigger pairing", pr["reason"] or "matched"))
        rows += [("rejected: ambiguous (two triggers, or one for two frames)", pr["ambiguous"]),
                 ("rejected: outliers of the fit", pr["outliers"]),
                 ("duplicated triggers dropped", pr["duplicate_triggers"]),
                 ("frames without a trigger (triggers lost)", pr["frames_without_trigger"]),
                 ("triggers without a frame (frames dropped)", pr["triggers_without_frame"]),
                 ("frames outside the triggers' span", pr["frames_outside_triggers"]),
                 ("triggers outside the video's span", pr["triggers_outside_video"]),
                 ("trigger period, ms", pr["period_ms"]), ("pairing tolerance, ms", pr["tolerance_ms"])]
    out.append(_table(("item", "value"), rows, left=1))
    ve = v.get("vision_errors")
    out.append('<h3 id="vision-table">Vision errors against the fused solution</h3>')
    if ve:
        bins = ve["bins"]
        head = ["distance from threshold"] + [f"{int(b['bin_m'][0])}-{int(b['bin_m'][1])} m"
                                              for b in bins]
        rows = []
        for name, label in _VISION_ROWS:
            rows.append([f"{label} bias"] + [b[name]["bias"] for b in bins])
            rows.append([f"{label} std"] + [b[name]["std"] for b in bins])
        rows.append(["detection rate"] + [b["detection_rate"] for b in bins])
        rows.append(["frames"] + [b["frames"] for b in bins])
        rows.append(["fixes fused"] + [b["fused"] for b in bins])
        out.append(f"<p>Each fix (camera pose from the detector) minus the fused solution "
                   f"({_e(ve['reference'])}, camera pose through its mount) at the frame's capture "
                   "time, binned by the fused camera distance before the threshold; altitude "
                   "-Y<sub>R</sub>, lateral X<sub>R</sub>, longitudinal Z<sub>R</sub>, std with "
                   f"ddof 1. The fused solution includes these fixes. {ve['fixes_compared']} fixes "
                   f"compared; {ve['frames_without_fused_solution']} frames outside the fused "
                   "solution.</p>")
        out.append(_table(head, rows))
    else:
        out.append("<p>No fused solution (no filter run).</p>")
    if an.overlays:
        out.append('<h3 id="overlays">Detection overlays</h3><p>Detected bars (green), the near '
                   "edge between the runway corners (yellow), the key features (red); a frame "
                   "without a detection shows its reason.</p>")
        for o in an.overlays:
            what = (f"detected at {fmt(o['distance_m'])} m" if o["detected"]
                    else f"not detected: {o['reason']}")
            out.append(f'<figure><img alt="frame {o["frame"]}" src="data:image/jpeg;base64,'
                       f'{o["jpeg_base64"]}"><figcaption>frame {o["frame"]}, t = {fmt(o["t_s"])} s, '
                       f"{_e(what)}</figcaption></figure>")
    return "".join(out)


def _integrity(an) -> str:
    out = ['<h2 id="integrity">Integrity</h2>']
    s = an.summary.get("integrity")
    if not s:
        out.append("<p>Integrity monitor not run (use <code>--integrity</code>).</p>")
        return "".join(out)
    out.append(_table(("item", "value"), [
        ("decision epochs", s["statuses"]), ("available fraction", s["available_fraction"]),
        ("epochs in alert", s["alerts"]), ("HAL, m", s["hal_m"]), ("VAL, m", s["val_m"]),
        ("HPL median, m", s["hpl_m"]["median"]), ("HPL max, m", s["hpl_m"]["max"]),
        ("VPL median, m", s["vpl_m"]["median"]), ("VPL max, m", s["vpl_m"]["max"]),
        ("excluded sensors", ", ".join(s["excluded"]) or "none")], left=1))
    st = an.integrity
    if st:
        fig, ax = _figure(1, 1)
        t = np.array([x.t_ns for x in st], float) / 1e9
        a = ax[0, 0]
        a.plot(t, [x.hpl_m for x in st], label="HPL")
        a.plot(t, [x.vpl_m for x in st], label="VPL")
        a.axhline(s["hal_m"], color="C0", ls="--", lw=0.8, label="HAL")
        a.axhline(s["val_m"], color="C1", ls="--", lw=0.8, label="VAL")
        for e in an.integrity_events:
            if e.kind in ("sensor_excluded", "fault_detected", "alert"):
                a.axvline(e.t_ns / 1e9, color="r", lw=0.6, alpha=0.5)
        a.set_xlabel("time, s"), a.set_ylabel("m"), a.legend(fontsize=7), a.set_yscale("log")
        out.append(_png(fig))
    if s["events"]:
        out.append(_table(("t, s", "kind", "sensor", "reason"),
                          [(e["t_s"], e["kind"], e["sensor"], e["reason"]) for e in s["events"][:200]],
                          left=0))
    return "".join(out)


def _faults(an) -> str:
    f = an.summary.get("faults")
    if not f:
        return ""
    out = ['<h2 id="faults">Injected faults</h2>',
           f"<p>From {_e(f['file'])}: {_e(', '.join(f['faults']))} (windows in seconds since "
           f"{fmt(f['t0_s'])} s). How the filter coped: the faulted run against the unfaulted "
           "one.</p>"]
    d = f.get("faulted_minus_unfaulted")
    if d:
        h, v = d["horizontal_m"], d["vertical_m"]
        out.append(_table(("faulted - unfaulted", "median, m", "p95, m", "max, m"), [
            ("horizontal", h["median"], h["p95"], h["max"]),
            ("vertical", v["median"], v["p95"], v["max"])]))
    rows = []
    for sensor in sorted(set(f.get("measurements_faulted", {})) | set(f.get("measurements_unfaulted", {}))):
        a = f.get("measurements_unfaulted", {}).get(sensor, {"fused": 0, "rejected": {}})
        b = f.get("measurements_faulted", {}).get(sensor, {"fused": 0, "rejected": {}})
        rows.append((sensor, a["fused"], sum(a["rejected"].values()), b["fused"],
                     sum(b["rejected"].values())))
    out.append(_table(("sensor", "fused, unfaulted", "rejected, unfaulted", "fused, faulted",
                       "rejected, faulted"), rows))
    if "excluded" in f:
        out.append(f"<p>Integrity monitor on the faulted run: excluded "
                   f"{_e(', '.join(f['excluded']) or 'nothing')}; {fmt(f['integrity_alerts'])} "
                   "epochs in alert.</p>")
    if an.fault_diff is not None and len(an.fault_diff.t_s):
        fig, ax = _figure(1, 1)
        ax[0, 0].plot(an.fault_diff.t_s, an.fault_diff.horizontal_m, label="horizontal")
        ax[0, 0].plot(an.fault_diff.t_s, an.fault_diff.vertical_m, label="vertical (up)")
        ax[0, 0].set_xlabel("time, s"), ax[0, 0].set_ylabel("faulted - unfaulted, m")
        ax[0, 0].legend(fontsize=7)
        out.append(_png(fig))
    return "".join(out)


def _events(s: Mapping[str, Any]) -> str:
    ev = s.get("events") or []
    if not ev:
        return '<h2 id="events">Filter events</h2><p>None.</p>'
    return ('<h2 id="events">Filter events</h2>'
            + _table(("t, s", "kind", "message"), [(e["t_s"], e["kind"], e["message"])
                                                   for e in ev[:300]], left=0))


def _metadata(s: Mapping[str, Any]) -> str:
    md = s.get("metadata") or {}
    return ('<h2 id="metadata">Log defaults</h2><p>What the reader took from the log '
            "(docs/analyze.md).</p>" + _table(("key", "value"), sorted(md.items()), left=2))


def render(an) -> str:
    """The report page of an :class:`runwaynav.commands.analyze.Analysis`."""
    s = an.summary
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>runwaynav analyze: "
             f"{_e(Path(s['log']).name)}</title><style>{_CSS}</style></head><body>",
             f"<h1>runwaynav analyze: {_e(Path(s['log']).name)}</h1>",
             _summary(s), _agreement(s), _streams(s), _trajectory(an), _differences(an),
             _sensors(an), _video(an), _integrity(an), _faults(an), _events(s), _metadata(s),
             "</body></html>"]
    return "\n".join(parts)


def write_report(path: str | Path, an) -> None:
    """Write :func:`render` to ``path``."""
    Path(path).write_text(render(an), encoding="utf-8")
