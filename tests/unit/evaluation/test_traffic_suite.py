"""Traffic suite: its scenarios, the grouping over seeds, who leads, and the table, figures and report it writes."""

from __future__ import annotations

import csv

from mindcavs_proto import load_scenario
from typer.testing import CliRunner

from mindcavs.cli import app
from mindcavs.evaluation import traffic_suite as ts


def _run(density, share, mode, seed, *, reach=1.0, speed=11.0, conflicts=0, gaps=0):
    name = ts.SuiteCell(density, share, seed).params.name
    return {
        "run_id": f"{name}-{mode}-s{seed}", "scenario": name, "mode": mode, "seed": seed, "completed": reach == 1.0,
        "completion_time_s": 20.0, "gap_violations": gaps, "unnecessary_braking": 0,
        "unnecessary_braking_windowed": 0, "goal_reach_rate": reach, "mean_vehicle_completion_time_s": 15.0,
        "mean_speed_mps": speed, "background_mean_speed_mps": None, "mean_delay_s": 1.0,
        "standstill_vehicle_s": 0.0, "crashed_vehicles": 0, "lane_conflict_frames": conflicts, "wall_time_s": 2.0,
    }


def _runs():
    runs = []
    for seed in (100, 101):
        runs += [_run(8, 1.0, "ia", seed, reach=0.5, speed=11.0, conflicts=2),
                 _run(8, 1.0, "mind", seed, reach=1.0, speed=10.0 + seed - 100, conflicts=0),
                 _run(16, 0.5, "ia", seed, reach=1.0, speed=12.0, gaps=1),
                 _run(16, 0.5, "mind", seed, reach=1.0, speed=11.0, gaps=1)]
    return runs + [{"run_id": "S1-ia-s0", "scenario": "S1", "mode": "ia"}]  # not a suite run: ignored


def test_cells_cover_every_density_share_and_seed_and_scenarios_are_stable(tmp_path):
    cells = ts.suite_cells((8, 16), (1.0, 0.5), 3, 100)
    assert len(cells) == 12 and {c.seed for c in cells} == {100, 101, 102}
    paths = ts.write_scenarios(cells[:2], tmp_path)
    first = {c: p.read_bytes() for c, p in paths.items()}
    ts.write_scenarios(cells[:2], tmp_path)
    assert {c: p.read_bytes() for c, p in paths.items()} == first
    spec = load_scenario(paths[cells[0]])
    assert spec.name == "traffic_n8_c100_g50_s100" and len(spec.vehicles) == 8
    assert ts.group_of({"scenario": spec.name}) == (8, 1.0) and ts.group_of({"scenario": "S1"}) is None


def test_summary_groups_seeds_and_standing_says_who_leads():
    summary = ts.summarize_suite(_runs())
    assert list(summary) == [(8, 1.0), (16, 0.5)]
    assert summary[(8, 1.0)]["mind"]["mean_speed_mps"]["mean"] == 10.5
    assert summary[(8, 1.0)]["mind"]["mean_speed_mps"]["n"] == 2
    verdicts = {(v["vehicles"], v["metric"]): v for v in ts.standing(summary)}
    assert verdicts[(8, "goal_reach_rate")]["verdict"] == "leads"  # 1.0 against IA's 0.5
    assert verdicts[(8, "lane_conflict_frames")]["verdict"] == "leads"  # 0 against 2: lower is better
    assert verdicts[(8, "mean_speed_mps")]["verdict"] == "trails"  # 10.5 against 11.0
    assert verdicts[(8, "mean_speed_mps")]["ahead"] == ["ia"]
    assert verdicts[(16, "gap_violations")]["verdict"] == "ties"


def test_tables_figures_and_report(tmp_path):
    runs = _runs()
    summary = ts.summarize_suite(runs)
    md, csv_path = ts.write_tables(summary, tmp_path)
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 and rows[0]["vehicles"] == "8" and rows[0]["mode"] == "IA"
    assert rows[1]["goal_reach_rate mean ± std"] == "1.00 ± 0.00"
    assert "[" in rows[1]["mean_speed_mps CI95"]
    assert "### Lane-aware conflicts (frames) (lower is better)" in md.read_text()
    figures = ts.write_figures(summary, tmp_path)
    assert [f.name for f in figures] == [f"traffic_{m}.png" for m in ts.FIGURE_METRICS]
    assert all(f.read_bytes()[:4] == b"\x89PNG" for f in figures)
    report = ts.write_report([r for r in runs if ts.group_of(r)], summary, tmp_path, wall_s=321.0,
                             seeds=[100, 101], figures=figures).read_text()
    assert "seeds 100–101" in report and "took 321 s" in report
    assert "**MIND-CAVs leads**" in report and "**MIND-CAVs trails**" in report
    assert "8 vehicles, 100 % connected: Mean speed, connected vehicles (m/s): 10.50 vs best other IA 11.00" in report
    assert "![traffic_goal_reach_rate](traffic_goal_reach_rate.png)" in report


def test_bad_suite_options_are_named_before_anything_starts(tmp_path):
    runner = CliRunner()
    result = runner.invoke(app, ["evaluate", "--suite", "dense", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "--suite 'dense'" in result.output
    result = runner.invoke(app, ["evaluate", "--suite", "traffic", "--densities", "8,x", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "--densities" in result.output
    result = runner.invoke(app, ["evaluate", "--suite", "traffic", "--shares", "1.5", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "--shares" in result.output
