"""Property-based fuzz of the OpenAPI schema (schemathesis) against a running server: no 500s.

The schema is the app's own (``create_app().openapi()``, the same the server serves at
/openapi.json); every operation is called with the token and a fresh control lease, with a
bounded number of generated requests. The experiment and tune endpoints are left out (each
call would start a minutes-long subprocess); their validation is tested in test_service.py and
test_tune_job.py.
"""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error, response_schema_conformance, status_code_conformance

from backend.app import create_app
from backend.config import Settings
from serverproc import ServerProcess

# Random generation only (the deterministic "coverage" phase alone sends ~2000 requests).
CONFIG = schemathesis.Config.from_dict({"phases": {"coverage": {"enabled": False}, "stateful": {"enabled": False}},
                                        "generation": {"max-examples": 20}})
schema = schemathesis.openapi.from_dict(create_app(Settings(viser=False, foxglove_port=None)).openapi(),
                                        config=CONFIG)
schema = schema.exclude(path="/api/jobs/experiment").exclude(path="/api/jobs/tune")


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory):
    srv = ServerProcess(tmp_path_factory.mktemp("fuzz") / "var")
    yield srv
    assert srv.stop() in (0, -15), srv.log()
    assert "Traceback" not in srv.log(), srv.log()


def test_served_schema_is_the_apps(fuzz_server):
    served = httpx.get(fuzz_server.url + "/openapi.json", timeout=30).json()
    assert served["paths"].keys() == schema.raw_schema["paths"].keys()


@schema.parametrize()
@settings(max_examples=20, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
def test_no_server_errors(case, fuzz_server):
    headers = fuzz_server.operator("fuzzer")
    case.call_and_validate(base_url=fuzz_server.url, headers=headers,
                           checks=[not_a_server_error, status_code_conformance, response_schema_conformance])
