"""Routes of the audit API, one module per area."""
