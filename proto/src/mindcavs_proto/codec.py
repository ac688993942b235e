"""Codec: wire models to and from JSON bytes (UTF-8), with type adapters for unions."""

from __future__ import annotations

from functools import cache
from typing import Any, TypeVar

from pydantic import TypeAdapter, ValidationError

T = TypeVar("T")

ENCODING = "application/json"


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type; the message says why."""


@cache
def _adapter(message_type: Any) -> TypeAdapter[Any]:
    return TypeAdapter(message_type)


def encode(message: Any) -> bytes:
    """Serialise a wire model (or a union member) to compact JSON bytes."""
    return message.model_dump_json().encode("utf-8")


def decode(message_type: type[T] | Any, payload: bytes | bytearray | memoryview | str) -> T:
    """Parse bytes into `message_type` (a model class or an Annotated union); DecodeError on failure.

    Strict: what comes off the wire is never coerced (`"step": true`, `"step": "3"` or `"lane": 2.0` are errors);
    JSON's own forms stay valid (arrays for tuples, integers for floats). Python-side construction is not strict.
    """
    raw = payload if isinstance(payload, str) else bytes(payload)
    try:
        return _adapter(message_type).validate_json(raw, strict=True)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '(root)'}: {err['msg']}" for err in exc.errors()[:8]
        )
        name = getattr(message_type, "__name__", str(message_type))
        raise DecodeError(f"invalid {name}: {problems}") from None
