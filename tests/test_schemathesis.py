"""Property-based API tests: schemathesis generates requests from the live `/openapi.json`
of the real test stack and checks every answer against the document (no 5xx, documented
status codes, content types, headers and schemas, 405s with a correct Allow header).

Bounded to MAX_EXAMPLES per operation (a few hundred cases in all). Path parameters are
often replaced by a real job and upload of the caller, so the routes that need existing
resources are exercised beyond their 404s.
"""

from __future__ import annotations

from typing import Any

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="dev extra schemathesis")

from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from schemathesis import checks as st_checks  # noqa: E402
from stack import API_KEYS, Stack  # noqa: E402

import model.io as mio  # noqa: E402
from model.data.synthetic import generate_scene  # noqa: E402
from service.client import RegionTxClient  # noqa: E402

MAX_EXAMPLES = 20
CHECKS = [
    st_checks.not_a_server_error,
    st_checks.status_code_conformance,
    st_checks.content_type_conformance,
    st_checks.response_headers_conformance,
    st_checks.response_schema_conformance,
    st_checks.unsupported_method,
    st_checks.allow_header_conformance,
]
AUTH = {"Authorization": f"Bearer {API_KEYS['alice']}"}


@pytest.fixture(scope="module")
def real_ids(service_stack: Stack, tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """A succeeded job with ground truth and an unused upload, both alice's."""
    root = tmp_path_factory.mktemp("schemathesis")
    scene = generate_scene("room", 1500, seed=4)
    ply = root / "room.ply"
    mio.write_point_cloud(ply, mio.PointCloud(scene.xyz, scene.rgb), scene.instances.astype("i4"))
    with RegionTxClient(service_stack.api_url or "", api_key=API_KEYS["alice"]) as client:
        job = client.submit(ply, method="region-growing", ground_truth_field="instance")
        job = client.wait(job["id"], timeout_s=90)
        assert job["status"] == "succeeded", job["error"]
        upload = client.upload(ply)
    return {"job_id": job["id"], "upload_id": upload["id"]}


def test_api_answers_as_documented(service_stack: Stack, real_ids: dict[str, str]) -> None:
    schema = schemathesis.openapi.from_url(f"{service_stack.api_url}/openapi.json")
    failures: list[str] = []
    cases = 0
    for result in schema.get_all_operations():
        operation = result.ok()

        @given(case=operation.as_strategy())
        @settings(
            max_examples=MAX_EXAMPLES,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            database=None,
            phases=[Phase.explicit, Phase.generate],
        )
        def check(case: Any) -> None:
            nonlocal cases
            cases += 1
            path_parameters = case.path_parameters or {}
            if case.method.upper() != "DELETE" and cases % 2:
                for name in ("job_id", "upload_id"):
                    if name in path_parameters:
                        path_parameters[name] = real_ids[name]
            case.call_and_validate(headers=AUTH, checks=CHECKS, timeout=30)

        try:
            check()
        except Exception as exc:  # one failing operation must not hide the others
            failures.append(f"{operation.label}: {exc}"[:1500])
    assert not failures, "\n\n".join(failures)
    assert 100 <= cases <= 600, cases
