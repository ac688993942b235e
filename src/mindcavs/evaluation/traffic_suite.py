"""The traffic suite: generated densities x connected shares x modes x seeds, and its table, figures and report."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..traffic import TrafficParams, generate, to_toml
from .report import MODE_LABEL, MODE_ORDER

DENSITIES = (8, 16, 32)
CONNECTED_SHARES = (1.0, 0.5)
GOAL_SHARE = 0.5
LANES = 4
# Seeds of the suite's scenarios and runs: none of them was used while the code was developed (tests and
# development runs used seeds 0-7), so the suite reports on traffic nobody tuned for.
FIRST_SEED = 100

# (results.json field, label, True if higher is better)
SUITE_METRICS = (
    ("goal_reach_rate", "Goal reach (share of target vehicles)", True),
    ("mean_vehicle_completion_time_s", "Per-vehicle completion time (s)", False),
    ("mean_speed_mps", "Mean speed, connected vehicles (m/s)", True),
    ("mean_delay_s", "Delay against free flow per vehicle (s)", False),
    ("standstill_vehicle_s", "Standstill (vehicle-s under 2 m/s)", False),
    ("crashed_vehicles", "Collisions (vehicles crashed)", False),
    ("lane_conflict_frames", "Lane-aware conflicts (frames)", False),
    ("gap_violations", "Euclidean gap frames (< d_safe)", False),
)
FIGURE_METRICS = ("goal_reach_rate", "mean_speed_mps", "lane_conflict_frames", "gap_violations")


@dataclass(frozen=True)
class SuiteCell:
    """One generated scenario of the suite: a density, a connected share and a seed."""

    vehicles: int
    connected_share: float
    seed: int

    @property
    def params(self) -> TrafficParams:
        return TrafficParams(vehicles=self.vehicles, connected_share=self.connected_share, goal_share=GOAL_SHARE,
                             lanes=LANES, seed=self.seed)

    @property
    def group(self) -> str:
        """What the runs of several seeds are summarised under: density and share."""
        return f"n{self.vehicles}_c{round(self.connected_share * 100)}"


def suite_cells(densities: Sequence[int], shares: Sequence[float], runs: int, first_seed: int) -> list[SuiteCell]:
    """Every (density, share, seed) of the suite, in the order they are run."""
    return [SuiteCell(n, p, first_seed + i) for n in densities for p in shares for i in range(runs)]


def write_scenarios(cells: Iterable[SuiteCell], folder: Path) -> dict[SuiteCell, Path]:
    """Generate each cell's scenario into `folder` (the same bytes on every call) and return the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for cell in cells:
        params = cell.params
        path = folder / f"{params.name}.toml"
        text = to_toml(generate(params), f"mindcavs evaluate --suite traffic (density {cell.vehicles}, connected "
                                         f"share {cell.connected_share}, seed {cell.seed})")
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
        paths[cell] = path
    return paths


def group_of(run: dict[str, Any]) -> tuple[int, float] | None:
    """(density, connected share) of a suite run, from its generated scenario name; None for another run."""
    parts = str(run.get("scenario", "")).split("_")
    if len(parts) != 5 or parts[0] != "traffic":
        return None
    try:
        return int(parts[1][1:]), int(parts[2][1:]) / 100
    except ValueError:
        return None


def summarize_suite(runs: list[dict[str, Any]]) -> dict[tuple[int, float], dict[str, dict[str, dict[str, Any]]]]:
    """{(density, share): {mode: {metric: {"mean", "std", "ci95", "n"}}}} over the seeds of each group."""
    from sim_conductor.domain.metrics import summarize  # the conductor's own statistics (pure core)

    keyed = []
    for run in runs:
        group = group_of(run)
        if group is not None:
            keyed.append({**run, "scenario": f"{group[0]}|{group[1]}"})
    out: dict[tuple[int, float], dict[str, dict[str, dict[str, Any]]]] = {}
    for key, by_mode in summarize(keyed).items():
        density, share = key.split("|")
        out[(int(density), float(share))] = by_mode
    return dict(sorted(out.items(), key=lambda kv: (kv[0][0], -kv[0][1])))


def _modes(summary: dict[tuple[int, float], dict[str, Any]]) -> list[str]:
    present = {m for by_mode in summary.values() for m in by_mode}
    return [m for m in MODE_ORDER if m in present] + sorted(present - set(MODE_ORDER))


def _share_label(share: float) -> str:
    return f"{round(share * 100)} % connected"


def table_rows(summary: dict[tuple[int, float], dict[str, Any]]) -> list[dict[str, str]]:
    """One row per (density, share, mode): every suite metric as 'mean ± std' and its 95 % CI."""
    rows = []
    for (density, share), by_mode in summary.items():
        for mode in _modes(summary):
            stats = by_mode.get(mode)
            if stats is None:
                continue
            row = {"vehicles": str(density), "connected": f"{round(share * 100)} %",
                   "mode": MODE_LABEL.get(mode, mode), "runs": str(stats["completion_time_s"]["n"])}
            for metric, _label, _ in SUITE_METRICS:
                stat = stats.get(metric)
                if stat is None:
                    row[f"{metric} mean ± std"], row[f"{metric} CI95"] = "–", "–"
                else:
                    lo, hi = stat["ci95"]
                    row[f"{metric} mean ± std"] = f"{stat['mean']:.2f} ± {stat['std']:.2f}"
                    row[f"{metric} CI95"] = f"[{lo:.2f}, {hi:.2f}]"
            rows.append(row)
    return rows


def write_tables(summary: dict[tuple[int, float], dict[str, Any]], out_dir: Path) -> tuple[Path, Path]:
    """traffic_table.csv (every column) and traffic_table.md (one table per metric, modes as rows)."""
    rows = table_rows(summary)
    csv_path, md_path = out_dir / "traffic_table.csv", out_dir / "traffic_table.md"
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["vehicles", "connected", "mode"])
        writer.writeheader()
        writer.writerows(rows)
    md = io.StringIO()
    md.write("# Traffic suite: mean ± std [95 % CI] over seeds\n")
    groups = list(summary)
    for metric, label, higher in SUITE_METRICS:
        md.write(f"\n### {label} ({'higher' if higher else 'lower'} is better)\n\n| mode | "
                 + " | ".join(f"{d} veh, {round(p * 100)} %" for d, p in groups) + " |\n")
        md.write("|---" * (len(groups) + 1) + "|\n")
        for mode in _modes(summary):
            cells = []
            for group in groups:
                stat = summary[group].get(mode, {}).get(metric)
                cells.append("–" if stat is None else
                             f"{stat['mean']:.2f} ± {stat['std']:.2f} [{stat['ci95'][0]:.2f}, {stat['ci95'][1]:.2f}]")
            md.write(f"| {MODE_LABEL.get(mode, mode)} | " + " | ".join(cells) + " |\n")
    md_path.write_text(md.getvalue(), encoding="utf-8")
    return md_path, csv_path


def write_figures(summary: dict[tuple[int, float], dict[str, Any]], out_dir: Path) -> list[Path]:
    """One PNG per figure metric: the metric against density, one line per mode (with its 95 % CI as error
    bars), one panel per connected share."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {metric: label for metric, label, _ in SUITE_METRICS}
    shares = sorted({share for _, share in summary}, reverse=True)
    paths = []
    for metric in FIGURE_METRICS:
        fig, axes = plt.subplots(1, len(shares), figsize=(5.2 * len(shares), 4.0), squeeze=False, sharey=True)
        for ax, share in zip(axes[0], shares, strict=True):
            densities = sorted(d for d, p in summary if p == share)
            for mode in _modes(summary):
                points = [(d, summary[(d, share)].get(mode, {}).get(metric)) for d in densities]
                points = [(d, s) for d, s in points if s is not None]
                if not points:
                    continue
                xs = [d for d, _ in points]
                means = [s["mean"] for _, s in points]
                errors = [[s["mean"] - s["ci95"][0] for _, s in points], [s["ci95"][1] - s["mean"] for _, s in points]]
                ax.errorbar(xs, means, yerr=errors, marker="o", capsize=3, label=MODE_LABEL.get(mode, mode))
            ax.set_xticks(densities)
            ax.set_xlabel("vehicles")
            ax.set_title(_share_label(share))
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel(labels[metric])
        axes[0][-1].legend()
        fig.suptitle(f"{labels[metric]} against density (mean, 95 % CI)")
        fig.tight_layout()
        path = out_dir / f"traffic_{metric}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def standing(summary: dict[tuple[int, float], dict[str, Any]], mode: str = "mind") -> list[dict[str, Any]]:
    """Per (group, metric): whether `mode` leads (better than every other mode), ties the best, or trails it
    (and behind which), compared on the means."""
    out = []
    for (density, share), by_mode in summary.items():
        for metric, label, higher in SUITE_METRICS:
            ours = by_mode.get(mode, {}).get(metric)
            others = {m: s[metric]["mean"] for m, s in by_mode.items() if m != mode and metric in s}
            if ours is None or not others:
                continue
            value = ours["mean"]
            better = {m: v for m, v in others.items() if (v > value if higher else v < value) and abs(v - value) > 1e-9}
            equal = [m for m, v in others.items() if abs(v - value) <= 1e-9]
            verdict = "trails" if better else ("ties" if equal else "leads")
            best = max(others.items(), key=lambda kv: kv[1] if higher else -kv[1])
            out.append({"vehicles": density, "share": share, "metric": metric, "label": label, "verdict": verdict,
                        "value": value, "best_other": best, "ahead": sorted(better)})
    return out


def write_report(
    runs: list[dict[str, Any]], summary: dict[tuple[int, float], dict[str, Any]], out_dir: Path, *,
    wall_s: float, seeds: Sequence[int], figures: Sequence[Path],
) -> Path:
    """report.md: what ran, where MIND-CAVs leads and where it does not, the table, figures and wall time."""
    modes = _modes(summary)
    run_wall_s = sum(float(r.get("wall_time_s", 0.0)) for r in runs)
    seed_text = f"{seeds[0]}–{seeds[-1]}" if len(seeds) > 1 else str(seeds[0]) if seeds else "none"
    lines = [
        "# Traffic suite report", "",
        f"{len(runs)} runs: densities {', '.join(str(d) for d in sorted({d for d, _ in summary}))} vehicles on "
        f"{LANES} lanes; {', '.join(_share_label(p) for p in sorted({p for _, p in summary}, reverse=True))}; modes "
        f"{', '.join(MODE_LABEL.get(m, m) for m in modes)}; seeds {seed_text} (one generated scenario per density, "
        f"share and seed; half of the connected vehicles have a lane goal). No seed in this range was used while "
        "developing or testing the code.", "",
        f"The suite took {wall_s:.0f} s of wall time (every invocation that ran something, stacks started and "
        f"stopped included); the runs' own lockstep loops took {run_wall_s:.0f} s of it. The CPU is shared, so "
        "these times are what this machine gave, not a benchmark.", "",
        "## Where MIND-CAVs leads and where it does not", "",
    ]
    verdicts = standing(summary)
    if not verdicts or "mind" not in modes:
        lines += ["MIND-CAVs has no runs here, or no other mode to compare with.", ""]
    else:
        for verdict in ("leads", "ties", "trails"):
            items = [v for v in verdicts if v["verdict"] == verdict]
            if not items:
                continue
            lines.append(f"**MIND-CAVs {verdict}** ({len(items)} of {len(verdicts)} comparisons):")
            lines.append("")
            for v in items:
                best_mode, best_value = v["best_other"]
                detail = (f"{v['value']:.2f} vs best other {MODE_LABEL.get(best_mode, best_mode)} {best_value:.2f}")
                if v["ahead"]:
                    detail += f"; behind {', '.join(MODE_LABEL.get(m, m) for m in v['ahead'])}"
                lines.append(f"- {v['vehicles']} vehicles, {_share_label(v['share'])}: {v['label']}: {detail}")
            lines.append("")
        lines += ["Means are compared; read them with the confidence intervals in the table (with few seeds the "
                  "intervals overlap and a lead is not significant).", ""]
    lines += ["## Table", "", (out_dir / "traffic_table.md").read_text(encoding="utf-8").split("\n", 1)[1], "",
              "Metrics are defined in docs/metrics.md (traffic metrics). Collisions count vehicles whose "
              "highway-env crash flag was set (a two-vehicle collision counts 2).", "",
              "## Figures", ""]
    lines += [f"![{p.stem}]({p.name})" for p in figures] + [""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
