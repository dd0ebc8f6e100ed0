"""``sandbox plot DIR``: a run's ``run.json`` drawn as PNGs (the paper's figures and the
health series).

    clusters.png     cluster events per step: count, largest cluster, log2 size histogram
    stage_times.png  milliseconds per frame in each pipeline stage (and rendering)
    energy.png       kinetic, potential and total energy per frame, and the total's drift
    momentum.png     linear momentum per frame (x, y, z and |p|)
    overlap.png      deepest and mean overlap per frame (% of radius), contacts per frame

matplotlib is the optional ``plot`` extra, imported only here and only when plotting.
"""
from __future__ import annotations

import io
import json
import math
from pathlib import Path

from .export import PLOT_NAMES, Files, OutputError

FIGSIZE, DPI = (10.0, 6.5), 100          # 1000 x 650 pixels per PNG


class PlotError(Exception):
    """Bad input for ``sandbox plot`` (exit 2): one line naming the file."""


def load_run(run_dir: Path) -> dict:
    path = run_dir / "run.json"
    if not path.is_file():
        what = "no such file" if not path.exists() else "not a file"
        raise PlotError(f"sandbox plot: {path}: {what} (DIR must be the --out folder of a `sandbox run`)")
    try:
        doc = json.loads(path.read_text())
    except UnicodeDecodeError:
        raise PlotError(f"sandbox plot: {path}: not a text file") from None
    except json.JSONDecodeError as e:
        raise PlotError(f"sandbox plot: {path}: not valid JSON ({e.msg}, line {e.lineno})") from None
    except OSError as e:
        raise PlotError(f"sandbox plot: {path}: cannot read ({e.strerror})") from None
    if not isinstance(doc, dict) or "status" not in doc:
        raise PlotError(f"sandbox plot: {path}: not a sandbox run.json (no status)")
    series = doc.get("health_series")
    if not isinstance(series, list) or not all(isinstance(h, dict) for h in series):
        raise PlotError(f"sandbox plot: {path}: no frames recorded (status {doc.get('status')!r}: "
                        f"health_series is missing)")
    if not series:
        raise PlotError(f"sandbox plot: {path}: no frames recorded yet (status {doc.get('status')!r})")
    return doc


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise PlotError("sandbox plot: needs matplotlib, the `plot` extra: "
                        "pip install 'particle-sandbox[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_run(run_dir: Path, out_dir: Path | None = None) -> list[Path]:
    """Write the PNGs of ``run_dir/run.json`` into ``out_dir`` (default ``run_dir/plots``)."""
    doc = load_run(run_dir)
    plt = _pyplot()
    out_dir = run_dir / "plots" if out_dir is None else out_dir
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PlotError(f"sandbox plot: --out: cannot create {out_dir}: {e.strerror}") from None
    figures = dict(zip(PLOT_NAMES, (_clusters, _stage_times, _energy, _momentum, _overlap)))
    files, written = Files(), []
    try:
        for name, draw in figures.items():
            fig = plt.figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
            try:
                fig.suptitle(_title(doc, draw(fig, doc)), fontsize=12)
                buf = io.BytesIO()
                fig.savefig(buf, format="png", dpi=DPI)
            finally:
                plt.close(fig)
            try:
                files.write_bytes(out_dir / name, buf.getvalue())
            except OutputError as e:
                raise PlotError(f"sandbox plot: --out: {e}") from None
            written.append(out_dir / name)
    finally:
        files.cleanup()
    return written


def _title(doc: dict, what: str) -> str:
    scene = doc.get("scene") or {}
    n = doc.get("particle_count")
    head = f"{what} — {scene.get('name', '?')} ({n:,} particles, {doc.get('arch', '?')}, {doc.get('precision', '?')})" \
        if isinstance(n, int) else f"{what} — {scene.get('name', '?')}"
    if not doc.get("complete", doc.get("status") == "ok"):
        last = doc.get("last_frame")
        head += f"\n[incomplete run: {doc.get('status')}" + (f", last whole frame {last}]" if last is not None else "]")
    return head


def _frames(doc: dict):
    """Simulated time [s] of each recorded frame."""
    series = doc["health_series"]
    fps = doc.get("fps") or 1.0
    return [h.get("time", h.get("frame", i) / fps) for i, h in enumerate(series)]


def _column(doc: dict, key: str, scale: float = 1.0):
    return [(h.get(key) if isinstance(h.get(key), (int, float)) else math.nan) * scale for h in doc["health_series"]]


def _dots(n: int) -> dict:
    """Markers on the data points where there are few of them."""
    return {"marker": "o", "ms": 3} if n <= 60 else {}


def _no_data(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=11, color="0.35")
    ax.set_xticks([])
    ax.set_yticks([])


# ---------------------------------------------------------------------------- figures

def _clusters(fig, doc: dict) -> str:
    title = "Cluster events per step"
    ev = doc.get("cluster_events") or {}
    steps = ev.get("step") or []
    if not steps:
        _no_data(fig.subplots(1, 1), "run.json holds no cluster events: the clusters stage did not run, "
                                     "or the run stopped before its first step")
        return title
    axes = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [1, 1, 1.4]})
    dt = doc.get("dt") or 1.0
    t = [s * dt for s in steps]
    axes[0].plot(t, ev["cluster_count"], color="tab:blue", lw=1.2, **_dots(len(t)))
    axes[0].set_ylabel("clusters")
    from matplotlib.ticker import MaxNLocator
    axes[0].yaxis.set_major_locator(MaxNLocator(integer=True))
    axes[0].set_title("number of clusters (connected groups of touching particles)", fontsize=10, loc="left")
    n = doc.get("particle_count") or 0
    axes[1].plot(t, ev["cluster_largest"], color="tab:orange", lw=1.2, **_dots(len(t)))
    axes[1].set_ylabel("particles")
    axes[1].set_title("largest cluster" + (f" (of {n:,} particles)" if n else ""), fontsize=10, loc="left")
    if n:
        axes[1].set_ylim(0, max(max(ev["cluster_largest"]), 1) * 1.08)
    hists = ev.get("cluster_size_histogram_log2") or []
    bins = max((len(h) for h in hists), default=0)
    ax = axes[2]
    if bins == 0:
        _no_data(ax, "no clusters")
    else:
        import numpy as np
        from matplotlib.colors import LogNorm
        from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
        grid = np.zeros((bins, len(hists)))
        for j, h in enumerate(hists):
            grid[: len(h), j] = h
        masked = np.ma.masked_less_equal(grid, 0)
        half = 0.5 * dt
        im = ax.imshow(masked, aspect="auto", origin="lower", interpolation="nearest", cmap="viridis",
                       norm=LogNorm(vmin=1, vmax=max(1.0, float(grid.max()))),
                       extent=(t[0] - half, t[-1] + half, -0.5, bins - 0.5))
        ax.set_yticks(range(bins))
        ax.set_yticklabels([str(1 << k) if k == 0 else f"{1 << k}–{(1 << (k + 1)) - 1}" for k in range(bins)],
                           fontsize=8 if bins < 14 else 6)
        ax.set_ylabel("cluster size [particles]")
        ax.set_title("cluster size histogram (log2 bins; colour: number of clusters)", fontsize=10, loc="left")
        bar = fig.colorbar(im, ax=ax, pad=0.01, fraction=0.04, label="clusters")
        bar.ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        bar.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        bar.ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlim(t[0] - half, t[-1] + half)
    axes[-1].set_xlabel("simulated time [s]")
    for a in axes[:2]:
        a.grid(alpha=0.3)
    return title


def _stage_times(fig, doc: dict) -> str:
    synced = doc.get("stage_ms_synced", True)
    note = "" if synced else " (launch times only: cuda/vulkan without --profile)"
    s = doc.get("stage_ms_series") or {}
    frames, ms = s.get("frame") or [], s.get("ms") or {}
    ax = fig.subplots(1, 1)
    if not frames or not ms:
        title = "Mean time per step in each stage" + note
        stage_ms = doc.get("stage_ms") or {}
        if not stage_ms:
            _no_data(ax, "run.json has no stage times")
            return title
        names = list(stage_ms)
        ax.barh(names, [stage_ms[k] for k in names], color="tab:blue")
        ax.invert_yaxis()
        ax.set_xlabel("milliseconds per step (first call excluded)")
        ax.grid(axis="x", alpha=0.3)
        return title
    names = [k for k in ms if len(ms[k]) == len(frames)]
    cmap = __import__("matplotlib").colormaps["tab20"]
    ys = [ms[k] for k in names]
    labels = list(names)
    render = s.get("render_ms") or []
    if len(render) == len(frames) and any(render):
        ys.append(render)
        labels.append("render + write (PNG / video)")
    colours = [cmap(i % 20) for i in range(len(ys))]
    if len(frames) <= 60:             # few frames: one stacked bar each
        bottom = [0.0] * len(frames)
        for y, label, c in zip(ys, labels, colours):
            ax.bar(frames, y, bottom=bottom, label=label, color=c, width=0.8)
            bottom = [b + v for b, v in zip(bottom, y)]
        ax.set_xlim(frames[0] - 0.6, frames[-1] + 0.6)
    else:
        ax.stackplot(frames, ys, labels=labels, colors=colours, alpha=0.9, lw=0)
        ax.set_xlim(frames[0], frames[-1])
    from matplotlib.ticker import MaxNLocator
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("frame")
    substeps = doc.get("substeps")
    ax.set_ylabel("milliseconds per frame" + (f" ({substeps} steps)" if substeps else ""))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False, reverse=True)
    ax.text(0.0, -0.14, "each stage's first call (kernel compile) is left out, so frame 1 holds one step fewer",
            transform=ax.transAxes, fontsize=8, color="0.35")
    return "Time per frame in each pipeline stage" + note


def _energy(fig, doc: dict) -> str:
    t = _frames(doc)
    ke, pe, te = (_column(doc, k) for k in ("kinetic_energy", "potential_energy", "total_energy"))
    ax, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    ax.plot(t, ke, label="kinetic", color="tab:red", **_dots(len(t)))
    ax.plot(t, pe, label="potential (gravity)", color="tab:blue", **_dots(len(t)))
    ax.plot(t, te, label="total", color="black", lw=1.6, **_dots(len(t)))
    ax.set_ylabel("energy [J]")
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    e0 = next((e for e in te if math.isfinite(e)), math.nan)
    if math.isfinite(e0) and abs(e0) > 0:
        ax2.plot(t, [100.0 * (e - e0) / abs(e0) for e in te], color="black", **_dots(len(t)))
        ax2.set_ylabel("total − initial [%]")
        ax2.set_title(f"change of the total energy relative to the initial {e0:.4g} J",
                      fontsize=10, loc="left")
    else:
        ax2.plot(t, [e - e0 for e in te], color="black", **_dots(len(t)))
        ax2.set_ylabel("total − initial [J]")
    ax2.axhline(0.0, color="0.6", lw=0.8)
    ax2.set_xlabel("simulated time [s]")
    ax2.grid(alpha=0.3)
    return "Energy per frame"


def _momentum(fig, doc: dict) -> str:
    t = _frames(doc)
    p = [h.get("linear_momentum") or [math.nan] * 3 for h in doc["health_series"]]
    ax = fig.subplots(1, 1)
    for i, (axis, colour) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"))):
        ax.plot(t, [v[i] for v in p], label=f"$p_{axis}$", color=colour, **_dots(len(t)))
    ax.plot(t, [math.sqrt(sum(c * c for c in v)) for v in p], label="|p|", color="black", lw=1.6, ls="--",
            **_dots(len(t)))
    ax.set_xlabel("simulated time [s]")
    ax.set_ylabel("momentum [kg·m/s]")
    free = doc["health_series"][-1].get("momentum_free_axes")
    if free:
        ax.set_title("gravity does not act along " + ", ".join("xyz"[a] for a in free)
                     + ": there only walls and colliders change the momentum", fontsize=10, loc="left")
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    return "Linear momentum per frame"


def _overlap(fig, doc: dict) -> str:
    t = _frames(doc)
    ax, ax2 = fig.subplots(2, 1, sharex=True)
    deep = _column(doc, "penetration_frame_max", 100.0)
    mean = _column(doc, "penetration_frame_mean", 100.0)
    ax.plot(t, deep, label="deepest contact in the frame", color="tab:red", **_dots(len(t)))
    ax.plot(t, mean, label="mean over overlapping contacts", color="tab:blue", **_dots(len(t)))
    ax.set_ylabel("overlap [% of radius]")
    ax.set_title("penetration depth as a percentage of the particle radius", fontsize=10, loc="left")
    ax.legend(loc="best", fontsize=9)
    ax.grid(alpha=0.3)
    ax2.plot(t, _column(doc, "contacts"), label="contacts (last step of the frame)", color="tab:purple",
             **_dots(len(t)))
    ax2.plot(t, _column(doc, "overlapping_contacts"), label="of which overlapping", color="tab:orange",
             **_dots(len(t)))
    ax2.set_ylabel("contacts")
    ax2.set_xlabel("simulated time [s]")
    ax2.legend(loc="best", fontsize=9)
    ax2.grid(alpha=0.3)
    bad = [(k, max(_column(doc, k), default=0)) for k in ("outside_domain", "nonfinite_count")]
    warn = ", ".join(f"{k.replace('_', ' ')}: up to {int(v)}" for k, v in bad if v and math.isfinite(v) and v > 0)
    if any(h.get("contact_overflow") for h in doc["health_series"]):
        warn = ", ".join(filter(None, [warn, "the contact buffer overflowed"]))
    if warn:
        ax2.text(0.99, 0.95, warn, transform=ax2.transAxes, ha="right", va="top", color="tab:red", fontsize=9)
    return "Overlap and contacts per frame"
