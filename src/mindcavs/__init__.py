"""MIND-CAVs launcher: starts the router and every service as separate processes and reports the runs."""
