"""A campaign's results: statistics per gain set, the worst trials, figures, ``campaign.json``.

Per gain set and metric (over the runs that completed, i.e. the flight reached its end): the
mean, the 50th / 95th / 99th percentiles (linear interpolation, ``numpy.percentile``) and the
worst (largest: every metric reported is an error, an overshoot or a saturation, smaller is
better); per gain set the failure rates (``aborted`` = the flight's safety ended it, a breach;
``crash``; ``timeout``; ``invalid``), as fractions of its runs. The worst trials are the
completed runs ranked by the campaign's first metric (a completed run without that number
last); the failed runs are listed apart (``failed``: status, reason, seed, dispersions), without
a metric, since the number a flight ended early leaves (an aborted step's overshoot of -50 %)
would rank it as the best run or as a fake worst.

Figures (PNG, matplotlib with the Agg backend, imported only here): one histogram per metric
(all gain sets overlaid) and one scatter of the first metric against each dispersion (the
per-axis ones by their mean over the axes).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["summarize", "write_campaign_json", "write_figures", "markdown_table", "FAILURES"]

FAILURES = ("aborted", "crash", "timeout", "invalid")


def _scalar(v):
    if isinstance(v, list):
        return float(np.mean(v))
    return float(v)


def summarize(campaign, records: list[dict]) -> dict:
    """Statistics of the records (see the module docstring), plain data."""
    out: dict = {"gains": {}}
    first = campaign.metrics[0]
    for g in campaign.gains:
        recs = [r for r in records if r["gains"] == g.name]
        ok = [r for r in recs if r["status"] == "completed"]
        n = len(recs)
        stats = {}
        for m in campaign.metrics:
            x = np.array([r["metrics"][m] for r in ok if r["metrics"].get(m) is not None], dtype=float)
            if x.size:
                p50, p95, p99 = np.percentile(x, [50, 95, 99])
                stats[m] = {"n": int(x.size), "mean": float(x.mean()), "p50": float(p50), "p95": float(p95),
                            "p99": float(p99), "worst": float(x.max())}
            else:
                stats[m] = {"n": 0, "mean": None, "p50": None, "p95": None, "p99": None, "worst": None}
        fail = {k: (sum(r["status"] == k for r in recs) / n if n else None) for k in FAILURES}
        fail["any"] = (sum(r["status"] != "completed" for r in recs) / n) if n else None

        def badness(r):
            v = r["metrics"].get(first)
            return -math.inf if v is None else v

        # completed runs only, the largest first (stable: equal values keep the trial order)
        worst = sorted(ok, key=badness, reverse=True)[:campaign.worst]
        failed = sorted((r for r in recs if r["status"] != "completed"), key=lambda r: r["trial"])
        out["gains"][g.name] = {
            "file": g.file, "runs": n, "completed": len(ok), "metrics": stats, "failure_rate": fail,
            "worst": [{"trial": r["trial"], "status": r["status"], first: r["metrics"].get(first),
                       "sim_seed": r.get("sim_seed"), "dispersions": r.get("dispersions")}
                      for r in worst],
            "failed": [{"trial": r["trial"], "status": r["status"], "reason": r.get("error"),
                        "sim_seed": r.get("sim_seed"), "dispersions": r.get("dispersions")}
                       for r in failed]}
    return out


def write_campaign_json(path: str | Path, campaign, records: list[dict], stats: dict,
                        extra: dict | None = None) -> Path:
    """``campaign.json``: the campaign, the statistics, every record."""
    doc = {"campaign": campaign.to_dict(), "summary": stats, "records": records, **(extra or {})}
    p = Path(path)
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=False) + "\n")
    tmp.replace(p)
    return p


def write_figures(folder: str | Path, campaign, records: list[dict]) -> list[Path]:
    """Histograms per metric and scatters of the first metric vs each dispersion (PNG); their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    ok = [r for r in records if r["status"] == "completed"]
    for m in campaign.metrics:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        data = {g.name: [r["metrics"][m] for r in ok if r["gains"] == g.name and r["metrics"].get(m) is not None]
                for g in campaign.gains}
        allv = [v for vs in data.values() for v in vs]
        if allv:
            bins = np.linspace(min(allv), max(allv) if max(allv) > min(allv) else min(allv) + 1.0, 30)
            for name, vs in data.items():
                ax.hist(vs, bins=bins, alpha=0.5, label=f"{name} ({len(vs)})")
            ax.legend(fontsize=8)
        ax.set_xlabel(m)
        ax.set_ylabel("runs")
        ax.set_title(f"{campaign.name}: {m}", fontsize=9)
        fig.tight_layout()
        p = folder / f"hist_{_file_name(m)}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    first = campaign.metrics[0]
    names = list(campaign.dispersions)
    if names:
        cols = min(3, len(names))
        rows = math.ceil(len(names) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
        for ax, d in zip(axes.ravel(), names):
            for g in campaign.gains:
                pts = [(_scalar(r["dispersions"][d]), r["metrics"][first]) for r in ok
                       if r["gains"] == g.name and r["metrics"].get(first) is not None
                       and d in r.get("dispersions", {})]
                if pts:
                    x, y = zip(*pts)
                    ax.scatter(x, y, s=6, alpha=0.6, label=g.name)
            ax.set_xlabel(d, fontsize=8)
            ax.set_ylabel(first, fontsize=8)
        for ax in axes.ravel()[len(names):]:
            ax.set_visible(False)
        axes.ravel()[0].legend(fontsize=7)
        fig.tight_layout()
        p = folder / f"scatter_{_file_name(first)}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths


def _file_name(metric: str) -> str:
    """``position_steps[0].settled_after_s`` -> ``position_steps_0_settled_after_s``."""
    return "".join(c if c.isalnum() or c == "_" else "_" for c in metric).strip("_").replace("__", "_")


def _f(v) -> str:
    """4 significant digits (overshoots in %, errors in cm, fractions alike)."""
    return "-" if v is None else f"{v:.4g}"


def markdown_table(campaign, stats: dict) -> str:
    """A Markdown table per metric: gain sets x (mean, p50, p95, p99, worst) and the failure rates."""
    lines = []
    for m in campaign.metrics:
        lines += [f"**{m}** (completed runs)", "", "| gain set | n | mean | p50 | p95 | p99 | worst |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        for name, s in stats["gains"].items():
            x = s["metrics"][m]
            lines.append(f"| {name} | {x['n']} | {_f(x['mean'])} | {_f(x['p50'])} | {_f(x['p95'])} | "
                         f"{_f(x['p99'])} | {_f(x['worst'])} |")
        lines.append("")
    lines += ["**failure rate** (of all runs)", "",
              "| gain set | runs | breach (aborted) | crash | timeout | invalid | any |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for name, s in stats["gains"].items():
        fr = s["failure_rate"]
        lines.append(f"| {name} | {s['runs']} | " + " | ".join(
            "-" if fr[k] is None else f"{100 * fr[k]:.1f} %" for k in (*FAILURES, "any")) + " |")
    return "\n".join(lines) + "\n"


#: failed trials listed per gain set in docs/robustness.md (campaign.json keeps them all)
FAILED_LISTED = 20


def _dispersions_text(w: dict) -> str:
    return ", ".join(f"{k} " + ("[" + ", ".join(f"{x:.3g}" for x in v) + "]" if isinstance(v, list) else f"{v:.3g}")
                     for k, v in (w.get("dispersions") or {}).items())


def _ratio_text(a, b) -> str:
    if a is None or b is None or b == 0:
        return "-"
    return f"{a / b:.2f} x"


def robustness_markdown(campaign, stats: dict, run: dict, command: str) -> str:
    """docs/robustness.md: the campaign, the tables, which gain set holds up better and by how much."""
    first = campaign.metrics[0]
    g = stats["gains"]
    names = list(g)
    lines = [f"# Robustness campaign: {campaign.name}", "",
             "<!-- generated by the command below; do not edit by hand -->", "",
             f"Regenerate: `{command}`", "",
             f"Flight `{Path(campaign.flight).name}`, {run['trials']} trials x {len(names)} gain sets = "
             f"{sum(x['runs'] for x in g.values())} runs on the `{run['engine']}` engine, campaign seed "
             f"{campaign.seed} (trial i's dispersions come from (seed, i) alone: `offboard campaign "
             f"{Path(campaign.path).name} --replay i` flies it on the real stack). "
             + f"Run with {run['backend']}"
             + f", median wall time of one run {_f(run.get('run_wall_s'))} s, load average {run['load']:.1f} when "
               "this page was written (the machine may have been shared: the times are not benchmarks).", "",
             "Gain sets (rate loop; the outer loop is Table 6.3's K_bar for all three):", ""]
    for gs in campaign.gains:
        lines.append(f"- `{gs.name}`: " + (f"`{Path(gs.file).name}`" if gs.file else "the flight's own (Table 6.2, "
                                                                                        "the airframe's MC_*RATE_*)"))
    lines += ["", "Dispersions (each trial draws all of them; every gain set flies the same vehicles):", ""]
    for name, d in campaign.dispersions.items():
        args = ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in d.args.items())
        lines.append(f"- `{name}`: {d.dist}({args}){' per axis' if d.per_axis else ''}")
    if campaign.turbulence != "none":
        lines.append(f"- Dryden turbulence (MIL-F-8785C low altitude at {campaign.turbulence_height:g} m, "
                     "W20 = the trial's wind speed; offboard/vehicles/wind.py)")
    # verdict
    lines += ["", "## Which holds up better", ""]
    ranked = sorted(names, key=lambda n: (g[n]["failure_rate"]["any"] or 0.0,
                                          g[n]["metrics"][first]["p95"] if g[n]["metrics"][first]["p95"] is not None
                                          else math.inf))
    best = ranked[0]
    fb = g[best]["metrics"][first]
    lines.append(f"Ranked by failure rate, then by the 95th percentile of `{first}`: "
                 + " < ".join(f"`{n}`" for n in ranked) + ".")
    lines.append("")
    for n in ranked[1:]:
        fn = g[n]["metrics"][first]
        lines.append(f"- `{best}` against `{n}`: p95 {_f(fb['p95'])} vs {_f(fn['p95'])} "
                     f"({_ratio_text(fn['p95'], fb['p95'])}), mean {_f(fb['mean'])} vs {_f(fn['mean'])}, worst "
                     f"{_f(fb['worst'])} vs {_f(fn['worst'])}; "
                     f"failures {100 * (g[best]['failure_rate']['any'] or 0):.1f} % "
                     f"vs {100 * (g[n]['failure_rate']['any'] or 0):.1f} %.")
    for m in campaign.metrics[1:]:
        by = sorted((n for n in names if g[n]["metrics"][m]["p95"] is not None),
                    key=lambda n: g[n]["metrics"][m]["p95"])
        if by:
            lines.append(f"- `{m}`: lowest p95 `{by[0]}` ({_f(g[by[0]]['metrics'][m]['p95'])}), highest `{by[-1]}` "
                         f"({_f(g[by[-1]]['metrics'][m]['p95'])}).")
    lines += ["", "## Tables", "", markdown_table(campaign, stats), "## Worst trials", ""]
    for n in names:
        lines.append(f"`{n}` (completed runs, by `{first}`; replay with `--replay TRIAL`):")
        lines.append("")
        for w in g[n]["worst"]:
            lines.append(f"- trial {w['trial']}: {first} {_f(w.get(first))}; "
                         f"sim seed {w['sim_seed']}; {_dispersions_text(w)}")
        if not g[n]["worst"]:
            lines.append("- (no completed run)")
        lines.append("")
    lines += ["## Failed trials", "",
              "Runs that did not reach the end of the flight (breach = aborted by the flight's safety, crash, "
              "timeout, invalid), apart from the ranking above: the numbers a flight ended early leaves are not "
              "its performance.", ""]
    for n in names:
        fl = g[n].get("failed", [])
        lines.append(f"`{n}`: {len(fl)} of {g[n]['runs']} runs" + (":" if fl else "."))
        if fl:
            lines.append("")
        for w in fl[:FAILED_LISTED]:
            kind = "breach" if w["status"] == "aborted" else w["status"]
            reason = " ".join(str(w.get("reason") or "no reason recorded").split())
            lines.append(f"- trial {w['trial']} ({kind}): {reason}; sim seed {w['sim_seed']}; {_dispersions_text(w)}")
        if len(fl) > FAILED_LISTED:
            lines.append(f"- ... and {len(fl) - FAILED_LISTED} more (campaign.json's summary lists them all)")
        lines.append("")
    lines += ["## What this does and does not say", "",
              "- The vehicles are the project's model (offboard/vehicles/multirotor.py: the identified "
              "per-axis plant, rotor lag, delay, wind on the translational drag), not a real ANT-X; the "
              "dispersions span the ranges above and nothing else (mass, inertia, noise, link faults stay "
              "nominal unless the campaign file disperses them).",
              "- The three gain sets differ in the rate loop only: PX4 autotune's own attitude gain "
              "(`att_p` in its gains file) is not flown, the outer loop is Table 6.3's for all.",
              "- A metric's `n` below the runs completed: the summary has no number for those runs (e.g. "
              "a step that never settles within 5 cm before the end of the flight), not a failure."]
    if run["trials"] < 200:
        lines.append(f"- Percentiles of {run['trials']} trials are rough (p99 is among the two or three largest): "
                     "run the campaign's full trial count for the numbers to quote.")
    lines.append("")
    lines += ["Histograms and the scatter of the first metric against each dispersion are written beside "
              "`campaign.json` in the output folder (`hist_*.png`, `scatter_*.png`).", ""]
    return "\n".join(lines)
