"""A campaign's summary and figures, from its table (``flights.parquet``).

``summary.md`` / ``summary.json``: the pass rate against the stated tolerances, percentiles of the
excess per barrier kind, the 10 worst flights with the command that replays each, the errors.
``excess-by-kind.png``: the distribution of the excess per barrier kind.  ``excess-vs-parameters.png``:
each flight's worst excess against each drawn parameter, so a user sees which part of the envelope
fails.  ``scenarios/flight-NNNNN.toml``: every failed flight and the 10 worst, replayable exactly.
``safety-companion report DIR`` redraws all of it from the table.
"""
from __future__ import annotations

import json
import math
import statistics
from collections import Counter
from pathlib import Path

from .campaign import META, TABLE, TOLERANCE, UNITS, read_table

WORST = 10
PERCENTILES = (50, 90, 99)
# Drawn parameters worth a panel (numeric); categorical ones get their own panels.
NUMERIC_PARAMS = ("p_noise", "p_wind_ratio", "p_gust_ratio", "p_amp_ratio_x", "p_amp_ratio_z", "p_omega_x",
                  "p_omega_z", "p_limit_lateral_position_1", "p_limit_lateral_velocity_1", "p_limit_altitude_position_1",
                  "p_r_lateral_position", "p_pole_scale_lateral_position")
CATEGORICAL_PARAMS = ("p_profile", "p_start", "worst_kind")


def _pct(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    v = sorted(values)
    i = (len(v) - 1) * q / 100.0
    lo, hi = math.floor(i), math.ceil(i)
    return v[lo] + (v[hi] - v[lo]) * (i - lo)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def replay_command(out: Path, row: dict, mode: str) -> str:
    path = out / "scenarios" / f"flight-{row['flight']:05d}.toml"
    if mode == "sim":
        return f"safety-companion sim --scenario {path}"
    return f"safety-companion demo --scenario {path}" + (" --realtime" if mode == "realtime" else "")


def summarize(rows: list[dict], meta: dict, out: Path) -> dict:
    mode = meta.get("mode", "sim")
    verdicts = Counter(r["verdict"] for r in rows)
    kinds = {}
    for k, tol in TOLERANCE.items():
        ex = [r[f"excess_{k}"] for r in rows if _finite(r.get(f"excess_{k}"))]
        if not ex:
            continue
        over = [r for r in rows if _finite(r.get(f"excess_{k}"))
                and r[f"excess_{k}"] - (r.get(f"unavoidable_inside_{k}") or 0.0) > tol]
        kinds[k] = {"flights": len(ex), "held": len(ex) - len(over), "tolerance": tol, "unit": UNITS[k],
                    **{f"p{q}": _pct(ex, q) for q in PERCENTILES}, "max": max(ex),
                    "infeasible_steps": sum(r.get("infeasible_steps") or 0 for r in rows
                                            if _finite(r.get(f"excess_{k}")))}
    judged = [r for r in rows if r["verdict"] != "error" and _finite(r.get("worst_ratio"))]
    worst = sorted(judged, key=lambda r: -r["worst_ratio"])[:WORST]
    errors = Counter(r["error"].split("\n")[0][:160] for r in rows if r["verdict"] == "error")
    loads = [r["load_1m"] for r in rows if _finite(r.get("load_1m"))]
    walls = [r["wall_s"] for r in rows if _finite(r.get("wall_s"))]
    inside = [r for r in judged if r.get("p_start") == "inside"]
    return {
        "envelope": meta.get("envelope"), "seed": meta.get("seed"), "mode": mode, "flights": len(rows),
        "passed": verdicts.get("pass", 0), "failed": verdicts.get("fail", 0), "errors": verdicts.get("error", 0),
        "pass_rate": verdicts.get("pass", 0) / len(rows) if rows else math.nan,
        "tolerance": TOLERANCE, "kinds": kinds,
        "infeasible_steps_started_inside": sum(r.get("infeasible_steps") or 0 for r in inside),
        "flights_below_ground": sum(1 for r in judged if (r.get("below_ground_s") or 0) > 0),
        "worst": [{"flight": r["flight"], "kind": r["worst_kind"], "excess": r[f"excess_{r['worst_kind']}"],
                   "unavoidable": r.get(f"unavoidable_inside_{r['worst_kind']}") or 0.0, "ratio": r["worst_ratio"],
                   "profile": r.get("p_profile"), "start": r.get("p_start"), "paper": r.get("p_paper") or "",
                   "verdict": r["verdict"], "replay": replay_command(out, r, mode)} for r in worst],
        "error_messages": dict(errors.most_common(10)),
        "wall_s_median": statistics.median(walls) if walls else math.nan,
        "load_1m_median": statistics.median(loads) if loads else math.nan,
        "load_1m_max": max(loads) if loads else math.nan,
    }


def format_summary(s: dict) -> str:
    L = [f"# Campaign: envelope {s['envelope']!r}, seed {s['seed']}, mode {s['mode']}", "",
         f"**{s['passed']} of {s['flights']} flights held every barrier ({s['pass_rate'] * 100:.1f} %)**; "
         f"{s['failed']} failed, {s['errors']} ended in an error. A flight holds when, on the plant's truth, "
         f"every barrier's excess after entry (the Euclidean distance outside its set, design.md §9) is within "
         f"the tolerance beyond its unavoidable overshoot (position 5 mm, velocity 5 mm/s, tilt 10 mrad), "
         f"and it never touched the ground.", "",
         "| barrier | flights | held | p50 | p90 | p99 | max | unit | infeasible steps |",
         "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for k, d in s["kinds"].items():
        L.append(f"| {k} | {d['flights']} | {d['held']} | {d['p50']:+.4f} | {d['p90']:+.4f} | {d['p99']:+.4f} | "
                 f"{d['max']:+.4f} | {d['unit']} | {d['infeasible_steps']} |")
    L += ["", "Excess < 0: the flight never left the set (its closest approach to the boundary).", "",
          f"Infeasible steps in flights that started inside: {s['infeasible_steps_started_inside']}; "
          f"flights that touched the ground: {s['flights_below_ground']}. "
          f"Median wall time per flight {s['wall_s_median']:.2f} s; CPU load (1 min) median "
          f"{s['load_1m_median']:.2f}, max {s['load_1m_max']:.2f}.", "",
          f"## The {len(s['worst'])} worst flights", "",
          "| flight | barrier | excess | unavoidable | × tolerance | profile | start | verdict | replay |",
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for w in s["worst"]:
        start = w["start"] + (f" (paper: {w['paper']})" if w["paper"] else "")
        L.append(f"| {w['flight']} | {w['kind']} | {w['excess']:+.4f} | {w['unavoidable']:.4f} | {w['ratio']:.1f} | "
                 f"{w['profile']} | {start} | {w['verdict']} | `{w['replay']}` |")
    if s["error_messages"]:
        L += ["", "## Errors", ""] + [f"- {n}×: {m}" for m, n in s["error_messages"].items()]
    L += ["", "Figures: `excess-by-kind.png`, `excess-vs-parameters.png`; every flight is a row of "
          "`flights.parquet`."]
    return "\n".join(L) + "\n"


def draw_excess_by_kind(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    kinds = [k for k in TOLERANCE if any(_finite(r.get(f"excess_{k}")) for r in rows)]
    fig, axes = plt.subplots(len(kinds) or 1, 1, figsize=(10, 2.2 * max(1, len(kinds)) + 0.6), squeeze=False)
    for ax, k in zip(axes[:, 0], kinds):
        ex = [r[f"excess_{k}"] for r in rows if _finite(r.get(f"excess_{k}"))]
        tol = TOLERANCE[k]
        lo = min(ex + [-tol])
        hi = max(ex + [tol])
        lin = tol        # linear within ± the tolerance: the labels 0 and ±tol stay apart
        ax.set_xscale("symlog", linthresh=lin)
        edges = _symlog_edges(lo, hi, lin)
        ax.hist(ex, bins=edges, color="tab:blue")
        ax.set_xticks([x for x in ax.get_xticks() if x == 0 or abs(x) >= lin])   # none crowding 0
        ax.set_xlim(edges[0], edges[-1])
        ax.axvline(tol, color="k", ls="--", lw=1)
        ax.axvline(0.0, color="0.6", lw=0.8)
        held = sum(1 for e in ex if e <= tol)
        ax.set_title(f"{k}: {held}/{len(ex)} within {tol:g} {UNITS[k]} (dashed)", fontsize=10, loc="left")
        ax.set_ylabel("flights")
    axes[-1, 0].set_xlabel("excess after entry: distance outside the set (symlog; < 0 never left)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _symlog_edges(lo: float, hi: float, lin: float, n: int = 60) -> list[float]:
    """Bin edges evenly spaced on a symlog axis."""
    def f(x):
        return math.copysign(math.log10(1 + abs(x) / lin), x)

    def g(y):
        return math.copysign(lin * (10 ** abs(y) - 1), y)
    a, b = f(lo), f(hi)
    if b <= a:
        b = a + 1
    return [g(a + (b - a) * i / n) for i in range(n + 1)]


def draw_excess_vs_parameters(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    judged = [r for r in rows if _finite(r.get("worst_ratio"))]
    params = [p for p in NUMERIC_PARAMS if sum(_finite(r.get(p)) for r in judged) >= 2]
    cats = [p for p in CATEGORICAL_PARAMS if any(r.get(p) for r in judged)]
    panels = params + cats
    ncol = 4
    nrow = max(1, math.ceil(len(panels) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(16, 3.2 * nrow), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    colour = {"pass": "tab:green", "fail": "tab:red"}
    for ax, p in zip(axes.flat, panels):
        if p in cats:
            labels = sorted({str(r.get(p) or "-") for r in judged})
            xs = [labels.index(str(r.get(p) or "-")) + 0.3 * math.sin(13.7 * r["flight"]) for r in judged]
            ax.set_xticks(range(len(labels)))
            ax.set_xticklabels(labels, rotation=20, fontsize=7, ha="right")
            pts = list(zip(xs, judged))
        else:
            pts = [(r[p], r) for r in judged if _finite(r.get(p))]
        ax.scatter([x for x, _ in pts], [max(r["worst_ratio"], -1e3) for _, r in pts], s=8,
                   c=[colour.get(r["verdict"], "k") for _, r in pts], alpha=0.7)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_title(p.removeprefix("p_"), fontsize=9)
    for ax in axes[:, 0]:
        ax.set_ylabel("worst excess / tolerance")
    fig.suptitle("Each flight's worst barrier excess (beyond its unavoidable overshoot) over its tolerance; "
                 "red: failed, dashed: the tolerance", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_report(out: Path, rows: list[dict], meta: dict) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    s = summarize(rows, meta, out)
    keep = {w["flight"] for w in s["worst"]} | {r["flight"] for r in rows if r["verdict"] != "pass"}
    scen = out / "scenarios"
    scen.mkdir(exist_ok=True)
    for r in rows:
        if r["flight"] in keep:
            (scen / f"flight-{r['flight']:05d}.toml").write_text(r["scenario_toml"])
    (out / "summary.json").write_text(json.dumps(s, indent=2, default=float) + "\n")
    (out / "summary.md").write_text(format_summary(s))
    if rows:
        draw_excess_by_kind(rows, out / "excess-by-kind.png")
        draw_excess_vs_parameters(rows, out / "excess-vs-parameters.png")
    return s


def is_campaign(path: Path) -> bool:
    return (path / TABLE).is_file()


def report(path: Path) -> dict:
    """``safety-companion report DIR`` on a campaign directory: summary and figures from its table."""
    meta = json.loads((path / META).read_text()) if (path / META).exists() else {}
    rows = read_table(path / TABLE)
    return write_report(path, rows, meta)
