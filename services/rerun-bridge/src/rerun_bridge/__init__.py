"""Rerun recordings of MIND-CAVs runs: a Zenoh-only bridge process, the shared content logger, and export helpers."""
