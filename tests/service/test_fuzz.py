"""A schema-driven fuzz run of the API from the committed openapi.json: no response may be a 5xx, and none
may contradict the document (every schemathesis check: status codes, content types, response schemas,
headers such as a 405's Allow, invalid data refused)."""

from __future__ import annotations

from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="needs schemathesis (the dev extra)")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.specs.openapi.checks import positive_data_acceptance  # noqa: E402

from service.api.app import create_app  # noqa: E402
from service.api.manager import SessionManager  # noqa: E402
from service.api.settings import Settings  # noqa: E402
from service.api.store import MemoryStore  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _app() -> object:
    app = create_app(Settings(max_sessions=10_000), MemoryStore())
    # what the lifespan does, so that the fuzzer's ASGI calls find the manager
    app.state.settings = Settings(max_sessions=10_000)
    app.state.manager = SessionManager(MemoryStore(), app.state.settings)
    return app


APP = _app()
schema = schemathesis.openapi.from_path(str(ROOT / "openapi.json"))


@schema.parametrize()  # type: ignore[untyped-decorator]
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_errors_and_nothing_against_the_document(case: schemathesis.Case) -> None:  # type: ignore[name-defined]
    response = case.call(app=APP)
    assert response.status_code < 500, (
        f"{case.method} {case.formatted_path} → {response.status_code}: {response.text[:300]}"
    )
    # positive_data_acceptance is left out: it also counts as wrong a 422 for a rule that no schema can state
    # (an unknown model set's name, a stereo session without its baseline), which the document lists as
    # 422 invalid_parameters
    case.validate_response(response, excluded_checks=[positive_data_acceptance])
