"""MIND-CAVs MEC arbiter: decides intent requests against the active plans of its region, with an audit trail."""
