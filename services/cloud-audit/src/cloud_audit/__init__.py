"""MIND-CAVs cloud tier: ingest audit records from Zenoh into an append-only store and serve them over HTTP."""
