"""Base class and shared constants for every wire type."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

SCHEMA_VERSION = 1


class WireModel(BaseModel):
    """Immutable, strict pydantic model: unknown fields are errors, instances are hashable values."""

    model_config = ConfigDict(frozen=True, extra="forbid")
