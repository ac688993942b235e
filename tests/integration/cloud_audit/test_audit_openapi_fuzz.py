"""schemathesis against the app's own OpenAPI schema, in process (ASGI), on both engines: no 5xx, answers as documented.

Every operation is driven with hypothesis from schemathesis' strategies (schema examples, valid and invalid
data) and each answer goes through schemathesis' checks (`call_and_validate`).
"""

from __future__ import annotations

import os

import pytest
import schemathesis
from cloud_audit.api import create_app
from cloud_audit.samples import sample_frames, sample_manifest, sample_records, sample_result
from cloud_audit.store import AuditStore
from fastapi import HTTPException
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mindcavs_proto import AckDecision, AuditRecord, NackDecision, PlanDecision
from schemathesis import GenerationMode
from schemathesis.core.parameters import ParameterLocation
from schemathesis.specs.openapi.checks import positive_data_acceptance

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "25"))  # per operation, mode, engine: edges hit, suite fast
RUN = "S2-mind-s0"
AUTH = {"Authorization": "Bearer fuzz-admin"}


class EchoReplayer:
    """Re-decides every record as recorded (the arbiter's replay is tested elsewhere)."""

    def redecide(self, record: AuditRecord):
        fields = dict(
            request_id=record.request_id,
            run_id=record.run_id,
            vehicle_id=record.vehicle_id,
            mec_id=record.mec_id,
            decided_step=record.step,
            effective_step=record.effective_step,
            modelled_latency_s=0.3,
            rationale=record.rationale,
            reasoner=record.reasoner,
            verdict=record.verdict,
        )
        if record.kind == "NACK":
            return NackDecision(**fields)
        cls = AckDecision if record.kind == "ACK" else PlanDecision
        return cls(approved_plan=record.approved_plan, **fields)


def _inverted_window(query: dict | None) -> bool:
    try:
        return query is not None and float(query["from_s"]) > float(query["to_s"])
    except (KeyError, TypeError, ValueError):
        return False


@pytest.fixture
def api_schema(any_store: AuditStore):
    any_store.upsert_run(sample_manifest(RUN, scenario="S2"))
    any_store.add_result(sample_result(RUN, scenario="S2"))
    any_store.append_records(sample_records(RUN, 12))
    any_store.add_frames(RUN, sample_frames(RUN, 40))
    app = create_app(any_store, tokens={"fuzz-admin": "admin"}, replayer=EchoReplayer())  # type: ignore[arg-type]
    return schemathesis.openapi.from_asgi("/openapi.json", app)


def fuzz(api_schema, mode: GenerationMode) -> None:
    """Drive every operation with `mode` data (and the schema's examples) and check every answer."""
    operations = [result.ok() for result in api_schema.get_all_operations()]
    for operation in operations:
        strategies = [operation.as_strategy(generation_mode=mode)]
        if mode is GenerationMode.POSITIVE:
            strategies += api_schema.get_strategies_from_examples(operation)

        @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        @given(case=st.one_of(strategies))
        def call(case) -> None:
            # from_s > to_s is valid for the schema (it cannot relate two parameters) and refused by the API with
            # a 422 naming the reason; only that case is exempt from "schema-valid data must be accepted".
            excluded = [positive_data_acceptance] if _inverted_window(case.query) else None
            # Generated tokens are random, so the real one replaces them, except where the headers were made
            # invalid on purpose (negative mode): those go as generated, and must be refused (401 / 422).
            meta = getattr(case, "_meta", None)
            bad_headers = meta is not None and meta.is_negative_at(ParameterLocation.HEADER)
            case.call_and_validate(headers=None if bad_headers else AUTH, excluded_checks=excluded)

        call()


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_the_api_keeps_its_schema_and_never_fails_with_5xx(api_schema, mode: GenerationMode) -> None:
    assert len(list(api_schema.get_all_operations())) == 11
    fuzz(api_schema, mode)


def test_the_harness_does_catch_a_server_error(tmp_path) -> None:
    with AuditStore(f"sqlite:///{tmp_path / 'a.sqlite'}") as store:

        def broken() -> list:
            raise HTTPException(status_code=500, detail="a bug")  # an answered 500 (a raise would propagate)

        store.list_runs = broken  # type: ignore[method-assign]
        app = create_app(store, tokens={"fuzz-admin": "admin"})
        schema = schemathesis.openapi.from_asgi("/openapi.json", app)
        with pytest.raises(BaseException) as info:
            fuzz(schema, GenerationMode.POSITIVE)
        assert "Server error" in str(info.getrepr())
