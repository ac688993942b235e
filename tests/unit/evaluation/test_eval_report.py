"""Evaluation report: Table I layout, figures and report from a hand-built results.json."""

from __future__ import annotations

import csv

from sim_conductor.domain.metrics import summarize

from mindcavs.evaluation.report import table_rows, write_figures, write_report, write_tables


def _run(scenario, mode, seed, time_s, gaps=0, brakes=0, decisions=None):
    return {
        "run_id": f"{scenario}-{mode}-s{seed}", "scenario": scenario, "mode": mode, "seed": seed,
        "completed": time_s < 60, "completion_time_s": time_s, "gap_violations": gaps, "unnecessary_braking": 0,
        "unnecessary_braking_windowed": brakes, "decisions": decisions or {"ACK": 0, "PLAN": 0, "NACK": 0},
        "dir": "x",
    }


def _results():
    runs = [
        _run("S1", "ia", 0, 12.0, gaps=1), _run("S1", "ia", 1, 14.0, brakes=2),
        _run("S1", "mind", 0, 10.0, decisions={"ACK": 1, "PLAN": 1, "NACK": 0}),
        _run("S1", "mind", 1, 11.0, decisions={"ACK": 0, "PLAN": 1, "NACK": 1}),
    ]
    return {"runs": runs, "summary": summarize(runs)}


def test_table_has_mean_std_and_ci_per_metric_and_mode(tmp_path):
    results = _results()
    rows = table_rows(results["summary"])
    time_ia = next(r for r in rows if r["metric"].startswith("Completion") and r["mode"] == "IA")
    assert time_ia["S1 μ±σ"] == "13.00 ± 1.41"
    lo, hi = (float(x) for x in time_ia["S1 CI95"].strip("[]").split(","))
    assert lo < 13.0 < hi and round(hi - 13.0, 2) == round(13.0 - lo, 2)
    md, csv_path = write_tables(results["summary"], tmp_path)
    text = md.read_text()
    assert "Unnecessary braking, literal" in text and "2.16 km/h" in text
    with csv_path.open() as fh:
        assert len(list(csv.DictReader(fh))) == 4 * 2  # 4 metrics x 2 modes


def test_figures_and_report(tmp_path):
    results = _results()
    (png,) = write_figures(results["runs"], tmp_path)
    assert png.name == "S1_results.png" and png.read_bytes()[:4] == b"\x89PNG"
    report = write_report(results, tmp_path, rationales={"PLAN": ["delayed the lane change by 1.0 s"]},
                          decision_delays_s={"S1 mind": {"mean": 0.75, "max": 0.8, "n": 4}}).read_text()
    assert "| MIND-CAVs | 1 | 2 | 1 |" in report  # ACK/PLAN/NACK totals over runs
    assert "29.10 ± 1.17" in report  # the paper's reference column
    assert "fastest mode MIND-CAVs (10.5 s; all: MIND-CAVs 10.5 s, IA 13.0 s)" in report and "agrees with" in report
    assert "| S1 | MIND-CAVs | 4 | 0.75 | 0.80 |" in report
    assert "delayed the lane change" in report
