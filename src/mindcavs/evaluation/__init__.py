"""Evaluation: the paper's Table I, figures and report from a results.json (pure functions over files)."""
