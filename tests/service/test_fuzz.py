"""A schema-driven fuzz run from the committed openapi.json against the live service (a real uvicorn server
on a loopback port): no response may be a 5xx, and none may contradict the document (every schemathesis
check: status codes, content types, response schemas, headers such as a 405's Allow, invalid data refused;
all but one, below)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="needs schemathesis (the dev extra)")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.specs.openapi.checks import positive_data_acceptance  # noqa: E402

from service.api.settings import Settings  # noqa: E402
from service.api.store import MemoryStore  # noqa: E402
from service.demo import local_service  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
schema = schemathesis.openapi.from_path(str(ROOT / "openapi.json"))


@pytest.fixture(scope="module")
def live() -> Iterator[str]:
    with local_service(settings=Settings(max_sessions=10_000, workers=0), store=MemoryStore()) as (url, _):
        yield url


@schema.parametrize()  # type: ignore[untyped-decorator]
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_errors_and_nothing_against_the_document(case: schemathesis.Case, live: str) -> None:  # type: ignore[name-defined]
    response = case.call(base_url=live, timeout=30)
    assert response.status_code < 500, (
        f"{case.method} {case.formatted_path} → {response.status_code}: {response.text[:300]}"
    )
    # positive_data_acceptance is left out: it also counts as wrong a 422 for a rule that no schema can state
    # (an unknown model set's name, a stereo session without its baseline, a tracker override the DfvoConfig
    # tree does not have), which the document lists as 422 invalid_parameters
    case.validate_response(response, excluded_checks=[positive_data_acceptance])
