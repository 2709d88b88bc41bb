"""Contract tests generated from the service's OpenAPI spec (schemathesis): for every operation,
generated requests (valid and invalid) get responses whose status codes, content types and
bodies are the ones the spec declares, and never a server error.

The spec is built in-process at import (schemathesis generates the tests at collection time; its
lazy fixture loader does not run under pytest 9), and a test checks that the running service
serves exactly that spec. The service holds its jobs queued (nothing reaches Ray); the token's
prefixes are a scratch folder and the labelled dataset, so generated requests touch only those."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.config import SchemathesisConfig
from service_fixtures import Service

from services.app import create_app
from services.settings import ServiceSettings

EXAMPLES = 25
SPEC = create_app(ServiceSettings(database_url="sqlite:///:memory:")).openapi()
# Two statuses added to schemathesis' lists: a schema-valid request may still be refused with 400
# when a URI breaks a rule JSON Schema does not state (a '..' segment, a bad S3 bucket name), and
# an invalid one may be refused with 413 (too large) before it is even parsed.
CONFIG = SchemathesisConfig.from_dict(
    {
        "checks": {
            "positive_data_acceptance": {"expected-statuses": ["2xx", "400", "401", "403", "404", "409"]},
            "negative_data_rejection": {"expected-statuses": ["400", "401", "403", "404", "405", "409", "413", "422"]},
        }
    }
)
schema = schemathesis.openapi.from_dict(SPEC, config=CONFIG)


@pytest.fixture(scope="module")
def contract_service(ray_head, tmp_path_factory, labelled_service):
    root = tmp_path_factory.mktemp("contract")
    service = Service(root / "state", ray_head.dashboard, max_running_jobs=0).start()
    token = service.token(str(root), str(labelled_service.root / "datasets"))
    r = service.api(
        "/v1/datasets",
        "POST",
        token=token,
        body={"name": "kitchen-ds", "uri": str(labelled_service.root / "datasets" / "kitchen-ds")},
    )
    assert r.status == 201, r.body
    yield service, token
    service.stop()


def test_the_service_serves_this_spec(contract_service):
    service, _ = contract_service
    assert service.api("/openapi.json").json() == SPEC
    assert {
        "/v1/jobs",
        "/v1/jobs/{job_id}",
        "/v1/jobs/{job_id}/logs",
        "/v1/jobs/{job_id}/cancel",
        "/v1/datasets",
        "/v1/datasets/{name}/{scene}",
        "/v1/fields/{fid}/query",
    } <= set(SPEC["paths"])
    assert SPEC["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))
def test_the_api_keeps_its_contract(case, contract_service):
    service, token = contract_service
    case.call_and_validate(base_url=service.url, headers={"Authorization": f"Bearer {token}"}, timeout=60)
