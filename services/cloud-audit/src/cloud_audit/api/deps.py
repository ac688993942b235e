"""Dependencies of the routes: the store, access checks, validated parameters, error helpers."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Path, Request
from fastapi.exceptions import RequestValidationError
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel

from ..auth import AccessPolicy, Scope
from ..store import AuditStore

bearer = HTTPBearer(auto_error=False, description="A token of AUDIT_API_TOKENS")

# PostgreSQL text cannot hold NUL: an id with one cannot be stored, and is refused before any query.
ID_PATTERN = r"^[^\x00]+$"


class ErrorOut(BaseModel):
    """Body of 401, 403, 404 and 503 answers."""

    detail: str


class ParameterError(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorOut(BaseModel):
    """Body of 422 answers: what is wrong with which parameter."""

    detail: list[ParameterError]


def get_store(request: Request) -> AuditStore:
    """The store the app was created with."""
    return request.app.state.store


StoreDep = Annotated[AuditStore, Depends(get_store)]
RunId = Annotated[str, Path(pattern=ID_PATTERN, description="Run id", examples=["S2-mind-s0"])]
VehicleId = Annotated[str, Path(pattern=ID_PATTERN, description="Vehicle id", examples=["V2"])]
RecordId = Annotated[str, Path(pattern=ID_PATTERN, description="Audit record id", examples=["mec-1:3"])]


def _require(needed: Scope):  # noqa: ANN202 - a FastAPI dependency factory
    def check(request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
        policy: AccessPolicy = request.app.state.access
        denied = policy.check(credentials.credentials if credentials else None, needed)
        if denied is not None:
            headers = {"WWW-Authenticate": "Bearer"} if denied.status == 401 else None
            raise HTTPException(status_code=denied.status, detail=denied.reason, headers=headers)

    return check


require_read = _require("read")
require_admin = _require("admin")


def reject_unknown_query(request: Request) -> None:
    """422 for a query parameter the route does not know, or one given twice: a typo (`?vehicle=V2`) must not
    silently match everything, and `?kind=ACK&kind=NACK` must not silently mean NACK (every parameter is scalar)."""
    route = request.scope.get("route")
    dependant = getattr(route, "dependant", None)
    if dependant is None:
        return
    known = {p.alias for p in _all_query_params(dependant)}
    unknown = sorted(set(request.query_params) - known)
    if unknown:
        allowed = ", ".join(sorted(known)) or "none"
        raise bad_parameter(unknown[0], f"unknown query parameter {unknown[0]!r} (this route takes: {allowed})")
    repeated = sorted(name for name in known if len(request.query_params.getlist(name)) > 1)
    if repeated:
        raise bad_parameter(repeated[0], f"query parameter {repeated[0]!r} given more than once")


def _all_query_params(dependant: Any) -> list[Any]:
    params = list(dependant.query_params)
    for sub in dependant.dependencies:
        params += _all_query_params(sub)
    return params


AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorOut, "description": "Missing or unknown bearer token"},
    403: {"model": ErrorOut, "description": "The token lacks the route's scope"},
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorOut, "description": "Unknown id"}}
BAD_PARAMETERS: dict[int | str, dict[str, Any]] = {
    422: {"model": ValidationErrorOut, "description": "A bad or unknown query parameter, with the reason"}
}


def not_found(what: str, value: str) -> HTTPException:
    return HTTPException(status_code=404, detail=f"unknown {what} {value!r}")


def bad_parameter(name: str, message: str) -> RequestValidationError:
    """A 422 in FastAPI's own format, for checks that span parameters (e.g. from_s <= to_s)."""
    return RequestValidationError([{"type": "value_error", "loc": ("query", name), "msg": message, "input": None}])


def check_window(from_s: float | None, to_s: float | None) -> None:
    if from_s is not None and to_s is not None and from_s > to_s:
        raise bad_parameter("to_s", f"to_s ({to_s:g}) must not be before from_s ({from_s:g})")
