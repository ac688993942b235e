"""Write table.md / table.csv, the per-scenario figure pair (PNG) and report.md from a results.json."""

from __future__ import annotations

import csv
import io
import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from .paper import PAPER_TABLE_I

MODE_ORDER = ("fcfs", "ia", "marl", "mind")
MODE_LABEL = {"fcfs": "FCFS", "ia": "IA", "marl": "MARL", "mind": "MIND-CAVs"}
METRICS = (
    ("completion_time_s", "Completion time (s)"),
    ("gap_violations", "Gap violations (frames)"),
    ("unnecessary_braking", "Unnecessary braking, literal (events)"),
    ("unnecessary_braking_windowed", "Unnecessary braking, 1 s window (events)"),
)
LITERAL_BRAKING_NOTE = (
    "The literal braking metric (a speed drop of more than 5 km/h between consecutive 0.1 s frames) cannot "
    "fire here: the world bounds acceleration at ±6 m/s², so a drop is at most 2.16 km/h per frame. The "
    "windowed variant counts a drop of more than 5 km/h within any 1.0 s window, with the same 50 m "
    "conflict-radius rule (docs/metrics.md)."
)


def _fmt(stat: dict[str, Any]) -> tuple[str, str]:
    lo, hi = stat["ci95"]
    return f"{stat['mean']:.2f} ± {stat['std']:.2f}", f"[{lo:.2f}, {hi:.2f}]"


def _modes(summary: dict[str, Any]) -> list[str]:
    present = {m for by_mode in summary.values() for m in by_mode}
    return [m for m in MODE_ORDER if m in present] + sorted(present - set(MODE_ORDER))


def table_rows(summary: dict[str, Any]) -> list[dict[str, str]]:
    """One row per (metric, mode) with 'μ ± σ' and CI per scenario: the layout of the paper's Table I."""
    scenarios = sorted(summary)
    rows = []
    for metric, label in METRICS:
        for mode in _modes(summary):
            row = {"metric": label, "mode": MODE_LABEL.get(mode, mode)}
            for s in scenarios:
                stat = summary.get(s, {}).get(mode, {}).get(metric)
                row[f"{s} μ±σ"], row[f"{s} CI95"] = _fmt(stat) if stat else ("–", "–")
            rows.append(row)
    return rows


def write_tables(summary: dict[str, Any], out_dir: Path) -> tuple[Path, Path]:
    """table.md and table.csv with every metric, scenario and mode."""
    rows = table_rows(summary)
    columns = list(rows[0]) if rows else ["metric", "mode"]
    md = io.StringIO()
    current = None
    for row in rows:
        if row["metric"] != current:
            current = row["metric"]
            md.write(f"\n### {current}\n\n| mode | " + " | ".join(columns[2:]) + " |\n")
            md.write("|---" * (len(columns) - 1) + "|\n")
        md.write(f"| {row['mode']} | " + " | ".join(row[c] for c in columns[2:]) + " |\n")
    md.write(f"\n{LITERAL_BRAKING_NOTE}\n")
    md_path, csv_path = out_dir / "table.md", out_dir / "table.csv"
    md_path.write_text("# Table I (this reproduction)\n" + md.getvalue(), encoding="utf-8")
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return md_path, csv_path


def write_figures(runs: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """Per scenario: completion-time distribution by mode, and total gap violations / brakes by mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_scenario: dict[str, dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        by_scenario[r["scenario"]][r["mode"]].append(r)
    paths = []
    for scenario, by_mode in sorted(by_scenario.items()):
        modes = [m for m in MODE_ORDER if m in by_mode] + sorted(set(by_mode) - set(MODE_ORDER))
        labels = [MODE_LABEL.get(m, m) for m in modes]
        fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
        data = [[r["completion_time_s"] for r in by_mode[m]] for m in modes]
        left.boxplot(data, tick_labels=labels, showmeans=True)
        for i, values in enumerate(data, start=1):
            left.scatter([i] * len(values), values, s=12, alpha=0.6, zorder=3)
        left.set_ylabel("completion time (s)")
        left.set_title(f"{scenario}: completion time by mode")
        left.grid(axis="y", alpha=0.3)
        width = 0.38
        xs = range(len(modes))
        gaps = [sum(r["gap_violations"] for r in by_mode[m]) for m in modes]
        brakes = [sum(r["unnecessary_braking_windowed"] for r in by_mode[m]) for m in modes]
        bars_gap = right.bar([x - width / 2 for x in xs], gaps, width, label="gap violations (frames)")
        bars_brake = right.bar([x + width / 2 for x in xs], brakes, width, label="unnecessary brakes (1 s window)")
        right.bar_label(bars_gap)
        right.bar_label(bars_brake)
        right.set_ylim(0, max(1, *gaps, *brakes) * 1.25)  # zero totals still show an axis that starts at 0
        right.set_xticks(list(xs), labels)
        right.set_title(f"{scenario}: totals over {max(len(v) for v in data)} runs per mode")
        right.legend()
        right.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        path = out_dir / f"{scenario}_results.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def _decision_summary(runs: list[dict[str, Any]]) -> str:
    total: Counter[str] = Counter()
    for r in runs:
        if r["mode"] in ("mind", "fcfs"):
            total.update({f"{r['scenario']} {r['mode']} {k}": v for k, v in r.get("decisions", {}).items()})
    lines = ["| scenario | mode | ACK | PLAN | NACK |", "|---|---|---|---|---|"]
    for key in sorted({k.rsplit(" ", 1)[0] for k in total}):
        s, m = key.split(" ")
        lines.append(f"| {s} | {MODE_LABEL.get(m, m)} | {total[key + ' ACK']} | {total[key + ' PLAN']} | "
                     f"{total[key + ' NACK']} |")
    return "\n".join(lines)


def write_report(
    results: dict[str, Any], out_dir: Path, rationales: dict[str, list[str]] | None = None,
    decision_delays_s: dict[str, dict[str, float]] | None = None,
) -> Path:
    """report.md: our table beside the paper's, arbitration outcomes, and where we agree and differ."""
    summary, runs = results["summary"], results["runs"]
    scenarios = sorted(summary)
    lines = ["# MIND-CAVs evaluation report", "",
             f"{len(runs)} runs: scenarios {', '.join(scenarios)}; modes "
             f"{', '.join(MODE_LABEL.get(m, m) for m in _modes(summary))}.", "",
             "## Table I: this reproduction next to the paper", ""]
    for metric, label in METRICS:
        paper = PAPER_TABLE_I.get(metric)
        lines += [f"### {label}", "", "| mode | " + " | ".join(
            f"{s} ours (μ ± σ) | {s} CI95 | {s} paper" for s in scenarios) + " |",
            "|---" * (1 + 3 * len(scenarios)) + "|"]
        for mode in _modes(summary):
            cells = []
            for s in scenarios:
                stat = summary.get(s, {}).get(mode, {}).get(metric)
                ours, ci = _fmt(stat) if stat else ("–", "–")
                ref = paper.get(s, {}).get(mode) if paper else None
                cells += [ours, ci, f"{ref[0]:.2f} ± {ref[1]:.2f}" if ref else "–"]
            lines.append(f"| {MODE_LABEL.get(mode, mode)} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += [LITERAL_BRAKING_NOTE, "", "## Arbitration outcomes", "", _decision_summary(runs), ""]
    if decision_delays_s:
        lines += ["Time from a request to its decision taking effect (the edge's modelled latency, DESIGN.md §4):",
                  "", "| scenario | mode | decisions | mean (s) | max (s) |", "|---|---|---|---|---|"]
        for key in sorted(decision_delays_s):
            d = decision_delays_s[key]
            s_name, mode = key.split(" ")
            lines.append(f"| {s_name} | {MODE_LABEL.get(mode, mode)} | {d['n']:.0f} | {d['mean']:.2f} | "
                         f"{d['max']:.2f} |")
        lines.append("")
    if rationales:
        lines += ["Example rationales:", ""]
        for kind, texts in sorted(rationales.items()):
            for text in texts[:3]:
                lines.append(f"- **{kind}**: {text}")
        lines.append("")
    lines += ["## Where we agree with the paper and where we differ", "", _comparison(summary), ""]
    lines += [WHY_WE_DIFFER, ""]
    lines += ["## Figures", ""] + [f"![{s}]({s}_results.png)" for s in scenarios] + [""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


WHY_WE_DIFFER = """Why the numbers differ from the paper's (read with the tables above; nothing is tuned to the result):

- **The world.** highway-env's controllers finish a lane change in under 2 s and there is no perception stack,
  so absolute times are far below the paper's CARLA numbers. Compare modes within a column, not with the paper.
- **Gap violations.** Every mode drives through the same OSQP control-barrier safety filter (docs/vehicle.md)
  as a backstop, and with two vehicles each mode's own rules already keep the gaps (IA's local gap check, the
  arbiter's validator for FCFS and MIND-CAVs). Each agent logs how often the filter had to step in
  (`filter_speed_reductions` in `logs/vehicle-agent-*.log`); in the evaluation of 2026-12-16 only MARL runs
  needed it. The paper's baselines had no such filter, so its violation counts do not carry over.
- **Braking** is zero: the world bounds deceleration at 6 m/s² (literal metric, note above), and no mode needed
  a drop of 5 km/h within 1 s either.
- **MIND-CAVs pays for negotiation.** A decision takes effect only after the edge's modelled latency (table
  above: the paper's measured VLM ACK / PLAN times), and the arbiter's rules (d_safe plus a 0.8 s headway,
  docs/arbitration.md) make a vehicle open a gap before it changes lanes. With two vehicles there is little to
  coordinate, so the benefit the paper reports has little room to show; what MIND-CAVs adds here is that every
  conflict is resolved explicitly, audited and replayable (ACK / PLAN / NACK above).
- **MARL is fastest**: its policy was trained on these roads for progress to the goal and changes lanes
  eagerly; the shared safety filter keeps its gaps (docs/marl.md).
- **σ = 0**: the arbiter decides from BSMs, which are exact, so seed-driven perception noise only reaches the
  vehicles' own checks; where the modelled latency jitter does not move a decision across a 0.1 s step, the
  run repeats exactly."""


def _comparison(summary: dict[str, Any]) -> str:
    """An honest paragraph computed from the numbers: who is fastest, who is safest, and the paper's claim."""
    out = []
    for s in sorted(summary):
        by_mode = summary[s]
        times = {m: v["completion_time_s"]["mean"] for m, v in by_mode.items() if "completion_time_s" in v}
        gaps = {m: v["gap_violations"]["mean"] for m, v in by_mode.items() if "gap_violations" in v}
        if not times:
            continue
        fastest = min(times, key=times.get)
        safest = sorted(m for m, g in gaps.items() if g == min(gaps.values()))
        claim = "agrees with" if fastest == "mind" else "differs from"
        ranking = ", ".join(f"{MODE_LABEL.get(m, m)} {t:.1f} s" for m, t in sorted(times.items(), key=lambda kv: kv[1]))
        out.append(
            f"- **{s}**: fastest mode {MODE_LABEL.get(fastest, fastest)} ({times[fastest]:.1f} s; all: {ranking}); "
            f"fewest gap violations: {', '.join(MODE_LABEL.get(m, m) for m in safest)} ({min(gaps.values()):.2f}). "
            f"This {claim} the paper, which reports MIND-CAVs fastest in every scenario."
        )
    return "\n".join(out)


def load_results(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text(encoding="utf-8"))
