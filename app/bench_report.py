"""The suite's report: markdown tables and the two plots (scaling, Pareto), from ``suite.json``.

``write_report(doc, out, docs)`` writes ``out/benchmarks_suite.md`` (and, with ``docs``, the
same file and its PNGs into ``docs/``: ``bench_scaling.png``, ``bench_pareto.png``).  Nothing
here measures; every number comes from the workers' JSON (app.bench_suite).
"""
from __future__ import annotations

import math
from pathlib import Path

STAGES = ("integrate_velocities", "broad_phase", "narrow_phase", "clusters", "collision_impulses",
          "contact_impulses", "integrate_positions")
SHORT = {"integrate_velocities": "vel", "broad_phase": "broad", "narrow_phase": "narrow", "clusters": "clusters",
         "collision_impulses": "collision", "contact_impulses": "contact", "integrate_positions": "pos"}
PHASE = {"fall": "free fall (frames 2+: the block lands at frame ~8)", "dam": "collapse"}
TIME_MARGIN = 0.9
"""A setting dominates the default only if it is at least 10 % faster (CPU time) at no more
error, or has at least 10 % less error at no more time: CPU times on the shared VM move by ~10 %
between runs of the same setting.  Where the repeats' times are known (``dominators``'s
``runs``), "faster" also needs every repeat of the setting faster than every repeat of the
default: the 2026-12-25 suite had settings that run the very same steps as the default (the
iteration cap of a two-body collision that converges in one sweep) 12-20 % faster by their
medians of 3, in runs of 0.05-0.1 s.  "No more time" stays the medians' comparison."""


def _mib(n) -> str:
    return "—" if n is None else f"{n / 2**20:,.0f}"


def _g(x, digits=3) -> str:
    if x is None:
        return "—"
    if isinstance(x, str):
        return x
    if x == 0:
        return "0"
    return f"{x:.{digits}g}"


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point dominates (less or equal time and error, one strictly)."""
    front = []
    for i, (t, e) in enumerate(points):
        if not any((t2 <= t and e2 <= e and (t2 < t or e2 < e)) for j, (t2, e2) in enumerate(points) if j != i):
            front.append(i)
    return front


def dominators(points, i: int, runs=None) -> list[int]:
    """Points that beat point ``i`` by more than the noise (TIME_MARGIN).  ``runs``: per point
    the times of its repeats (``points`` holds their medians), or None where unknown; a point's
    time range is then its repeats' (``TIME_MARGIN``'s docstring)."""
    def span(k):
        r = runs[k] if runs is not None and runs[k] else None
        return (min(r), max(r)) if r else (points[k][0], points[k][0])
    t, e = points[i]
    lo = span(i)[0]
    out = []
    for j, (t2, e2) in enumerate(points):
        if j == i:
            continue
        faster = t2 < TIME_MARGIN * t and span(j)[1] < lo
        if (faster and e2 <= e) or (e2 < TIME_MARGIN * e and t2 <= t):
            out.append(j)
    return out


def sweep_points(doc) -> dict:
    """case -> list of rows (f32 and f64) with the primary error attached as ``err``."""
    from .bench_cases import PRIMARY_ERROR
    out = {}
    for res in doc["sweep"]:
        if "error" in res:
            continue
        for row in res["rows"]:
            if row["setting"] == "reference":
                continue
            err = row["errors"].get(PRIMARY_ERROR[row["case"]])
            if err is None:
                continue
            out.setdefault(row["case"], []).append(dict(row, err=err))
    return out


def defaults_verdict(rows) -> tuple[str, list]:
    """("on the front" | "dominated by ...", front indices) for the f32 default of one case."""
    pts = [(r["cpu_s_per_simulated_s"], r["err"]) for r in rows]
    front = pareto_front(pts)
    idx = next((i for i, r in enumerate(rows) if r["setting"] == "default" and r["precision"] == "f32"), None)
    if idx is None:
        return "no default row", front
    beat = dominators(pts, idx, [r.get("cpu_s_per_simulated_s_runs") for r in rows])
    if not beat:
        strict = "on the front" if idx in front else "within the noise of the front"
        return strict, front
    names = ", ".join(f"{rows[j]['setting']} {rows[j]['precision']} ({pts[j][0] / pts[idx][0]:.2f}x the time, "
                      f"error {_g(pts[j][1])} vs {_g(pts[idx][1])})" for j in beat[:3])
    return f"**not on the front**: dominated by {names}", front


def scaling_table(rows) -> list[str]:
    head = ("| scene | particles | arch, threads | phase | steps timed | ms/step | CPU ms/step | M particle-steps/s "
            "| ns per particle-step | per stage ns/particle (" + ", ".join(SHORT[s] for s in STAGES) + ") "
            "| contacts | peak RSS MiB | estimate MiB | load |")
    lines = [head, "|" + "---|" * 14]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r.get('scene', '?')} | — | | | | error: {r['error']} | | | | | | | | |")
            continue
        fam = r["scene"].split("_")[0]
        st = ", ".join(_g(r["stage_ns_per_particle"].get(s), 2) for s in STAGES)
        lines.append(f"| {r['scene']} | {r['particles']:,} | {r['arch']}, {r['threads']} | {PHASE.get(fam, '')} | "
                     f"{r['steps']} | {r['ms_per_step']:.1f} | {r['cpu_ms_per_step']:.1f} | "
                     f"{r['particle_steps_per_s'] / 1e6:.2f} | {r['ns_per_particle_step']:.0f} | {st} | "
                     f"{r['contacts']:,} | {_mib(r['peak_rss'])} | {_mib(r['estimate'])} | "
                     f"{r.get('load_average', 0):.1f} |")
    return lines


def sweep_tables(doc) -> list[str]:
    from .bench_cases import PRIMARY_ERROR
    lines = []
    for case, rows in sweep_points(doc).items():
        verdict, front = defaults_verdict(rows)
        n = next((res["particles"] for res in doc["sweep"] if res.get("case") == case and "particles" in res), "?")
        lines += ["", f"#### {case} ({n} particles; Pareto error: `{PRIMARY_ERROR[case]}`) — default: {verdict}", ""]
        keys = sorted({k for r in rows for k in r["errors"] if k != "nonfinite"})
        lines.append("| setting | precision | steps | CPU s / simulated s | range | ms/step | front | "
                     + " | ".join(keys) + " |")
        lines.append("|" + "---|" * (7 + len(keys)))
        for i, r in enumerate(sorted(range(len(rows)), key=lambda j: rows[j]["cpu_s_per_simulated_s"])):
            row = rows[r]
            mark = "yes" if r in front else ""
            name = f"**{row['setting']}**" if row["setting"] == "default" else row["setting"]
            runs = row.get("cpu_s_per_simulated_s_runs") or []
            span = f"{min(runs):.3g}–{max(runs):.3g}" if len(runs) > 1 else "—"
            lines.append(f"| {name} | {row['precision']} | {row['steps']} | {row['cpu_s_per_simulated_s']:.3g} | "
                         f"{span} | {row['ms_per_step']:.2f} | {mark} | "
                         + " | ".join(_g(row["errors"].get(k)) for k in keys) + " |")
    return lines


def stress_table(rows) -> list[str]:
    lines = ["| case | particles (live) | steps | simulated s | NaN/Inf | centres beyond a wall | surfaces > slop into a wall "
             "| deepest overlap r (final) "
             "| energy growth / peak KE | peak RSS MiB | RSS growth after warm-up | wall s | result |",
             "|" + "---|" * 13]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r.get('case')} | | | | | | | | | | | | error: {r['error']} |")
            continue
        eg = "— (particles enter)" if r["energy_growth"] is None else f"{r['energy_growth']:.2e}"
        ok = "FAILED: " + r["failure"]["message"] if r.get("failure") else "finished"
        lines.append(f"| {r['case']}{' (full)' if r['full'] else ''} | {r['particles']:,} ({r['live_particles']:,}) | "
                     f"{r['steps']:,} | {r['simulated_s']:.2f} | {r['nonfinite']} | {r.get('escaped', '—')} | "
                     f"{r['outside_domain']} | "
                     f"{r['deepest_overlap_r']:.3g} ({r['final_deepest_overlap_r']:.3g}) | {eg} | "
                     f"{_mib(r['peak_rss'])} | {100 * r['rss_growth']:+.1f} % | {r['wall_s']:.0f} | {ok} |")
    return lines


def plot_scaling(rows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    good = [r for r in rows if "error" not in r]
    fams = sorted({r["scene"].split("_")[0] for r in good})
    fig, axes = plt.subplots(1, 1 + len(fams), figsize=(6 * (1 + len(fams)), 4.6))
    axes = list(axes) if hasattr(axes, "__len__") else [axes]
    ax = axes[0]
    for fam, marker in zip(fams, "os"):
        rs = sorted((r for r in good if r["scene"].startswith(fam)), key=lambda r: r["particles"])
        n = [r["particles"] for r in rs]
        ax.loglog(n, [r["ms_per_step"] for r in rs], marker=marker, label=f"{fam}: ms/step")
        ax.loglog(n, [r["particle_steps_per_s"] / 1e3 for r in rs], marker=marker, ls="--",
                  label=f"{fam}: k particle-steps/s")
    ax.set_xlabel("particles N")
    ax.set_title("whole step (cpu)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    for ax, fam in zip(axes[1:], fams):
        rs = sorted((r for r in good if r["scene"].startswith(fam)), key=lambda r: r["particles"])
        n = [r["particles"] for r in rs]
        for s in STAGES:
            ys = [r["stage_ns_per_particle"].get(s, math.nan) for r in rs]
            ax.loglog(n, ys, marker=".", label=SHORT[s])
        ax.loglog(n, [r["ns_per_particle_step"] for r in rs], "k-o", lw=2, label="whole step")
        ax.set_xlabel("particles N")
        ax.set_ylabel("ns per particle per step")
        ax.set_title(f"{fam}: cost per particle by stage ({PHASE.get(fam, '')[:20]})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_pareto(doc, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .bench_cases import PRIMARY_ERROR
    cases = sweep_points(doc)
    if not cases:               # no sweep point survived (every case failed): nothing to draw
        return
    cols = min(3, max(1, len(cases)))
    rows_n = -(-len(cases) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(5.6 * cols, 4.4 * rows_n), squeeze=False)
    for ax, (case, rows) in zip(axes.ravel(), cases.items()):
        floor = 1e-16
        t = [r["cpu_s_per_simulated_s"] for r in rows]
        e = [max(r["err"], floor) for r in rows]
        front = pareto_front(list(zip(t, [r["err"] for r in rows])))
        for i, r in enumerate(rows):
            color = "tab:blue" if r["precision"] == "f32" else "tab:orange"
            ax.scatter(t[i], e[i], c=color, s=22, zorder=3)
            ax.annotate(r["setting"].replace("solver ", "").replace("iterations", "it"), (t[i], e[i]), fontsize=6,
                        xytext=(3, 2), textcoords="offset points")
        fr = sorted(front, key=lambda i: t[i])
        ax.step([t[i] for i in fr], [e[i] for i in fr], where="post", c="k", lw=1, alpha=0.6, label="front")
        d = next((i for i, r in enumerate(rows) if r["setting"] == "default" and r["precision"] == "f32"), None)
        if d is not None:
            ax.scatter(t[d], e[d], marker="*", s=220, facecolors="none", edgecolors="red", lw=1.5, zorder=4,
                       label="scene default (f32)")
        ax.scatter([], [], c="tab:orange", s=22, label="f64")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("CPU s per simulated s")
        ax.set_ylabel(PRIMARY_ERROR[case] + " (0 drawn at 1e-16)")
        ax.set_title(case)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(cases):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_report(doc, out: Path, docs: Path | None) -> Path:
    m = doc["machine"]
    lines = ["# Benchmark suite (generated)", "",
             "Written by `make bench` (`sandbox bench --suite --docs docs`); do not edit by hand — run it again. "
             f"{'**Quick mode** (`--quick`): a shape check, not a measurement. ' if doc['quick'] else ''}",
             "",
             f"Machine: {m['cores']} cores, {m['cpu_model']} ({m['machine']}), Python {m['python']}, "
             f"Taichi {m['taichi']}; arch cpu; date {m['date']}; commit `{m['commit']}`; load average "
             f"{m['load_average'][0]:.1f} at the start, {m.get('load_average_end', [math.nan])[0]:.1f} at the end "
             f"(other sessions share the cores: compare ratios within this run); the suite took "
             f"{doc.get('seconds', 0) / 60:.1f} min.", ""]
    if doc["scaling"]:
        lines += ["## Scaling: cost against N", "",
                  "`scenes/bench/fall_*.toml` and `dam_*.toml` (bench/make_bench_scenes.py), f32, one warm-up frame "
                  "excluded, a sync after every stage. Falling blocks are timed in free fall (they land at frame ~8; "
                  "their speculative first-shell contacts are still built every step), dam breaks while collapsing. "
                  "The 1M scenes run one frame (4 steps) after the warm-up.", "",
                  "![scaling](bench_scaling.png)", ""] + scaling_table(doc["scaling"]) + [""]
    if doc["sweep"]:
        lines += ["## Run time against error", "",
                  "One world per case and precision, rewound and reconfigured per setting (`World.reconfigure`); one "
                  "factor at a time from the scene's defaults (bold), plus h/2 with twice the iterations. Time is the "
                  "process's CPU time in `World.step` per simulated second (less sensitive to the other sessions' load "
                  "than wall time); the per-step health reads are not timed. `front`: on the Pareto front of CPU time "
                  "against the case's error (f32 and f64 rows together). A default counts as dominated only by a "
                  f"setting at least {100 * (1 - TIME_MARGIN):.0f} % faster at no more error, or with at least "
                  f"{100 * (1 - TIME_MARGIN):.0f} % less error at no more time (medians); with its repeats "
                  "timed, faster also means every repeat of the setting faster than every repeat of the default "
                  "(the CPU s / simulated s column is the median, `range` the repeats' fastest and slowest).", "",
                  "![pareto](bench_pareto.png)"] + sweep_tables(doc) + [""]
        errs = [r for r in doc["sweep"] if "error" in r]
        lines += [f"- sweep {r.get('case')} {r.get('precision')}: error: {r['error']}" for r in errs]
    if doc["stress"]:
        lines += ["## Stress", "", "`sandbox stress` (report sizes; `--full` for the issue's sizes). Energy growth = "
                  "largest rise of the total energy over its start, per peak kinetic energy; RSS growth from the "
                  "second sample (after the compiling first frame) to the last.", ""] + stress_table(doc["stress"])
    for part, heading in (("paper", "The paper's tables, from the same machine"), ("peers", "Peers")):
        if not doc.get(part):
            lines += ["", f"## {heading}", "", f"Not run (`--parts {part}`; `make bench` runs it)."]
            continue
        lines += ["", f"## {heading}", ""]
        for r in doc[part]:
            lines += [f"### {r['title']}", "", f"`{r['command']}` ({r['seconds']:.0f} s)"
                      + (f" — **failed**: {r['error']}" if "error" in r else ""), "", r["stdout"].strip(), ""]
    if doc.get("kept_from"):
        lines += ["", "Parts kept from an earlier run: "
                  + ", ".join(f"{k} ({v})" for k, v in doc["kept_from"].items()) + "."]
    text = "\n".join(lines) + "\n"
    (out / "benchmarks_suite.md").write_text(text)
    targets = [out] + ([docs] if docs is not None else [])
    for d in targets:
        d.mkdir(parents=True, exist_ok=True)
        if d != out:
            (d / "benchmarks_suite.md").write_text(text)
        if doc["scaling"]:
            plot_scaling(doc["scaling"], d / "bench_scaling.png")
        if doc["sweep"]:
            plot_pareto(doc, d / "bench_pareto.png")
    return out / "benchmarks_suite.md"
