"""API fuzzing: schemathesis generates requests from the service's own OpenAPI document.

Every operation is fuzzed with valid (positive) and invalid (negative) data, with the token, against a
real uvicorn server. Each response must be no 5xx, carry a documented status code and content type,
match the documented schema, and never echo the token. At least ``MIN_CASES`` cases run in CI; the
run is deterministic (``derandomize``) and bounded by ``EXAMPLES`` per operation and mode.
"""

from __future__ import annotations

import time
from collections import Counter

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from .conftest import TOKEN

EXAMPLES = 24  # per operation and generation mode: ~29 operations x 2 modes -> ~1,300 cases
MIN_CASES = 1000
TIME_BUDGET_S = 240.0


def no_token_in_response(ctx, response, case) -> bool | None:  # noqa: ANN001 - schemathesis check signature
    """The token is never echoed, in the body or in a header."""
    blob = response.content or b""
    headers = " ".join(f"{k}: {v}" for k, v in response.headers.items())
    if TOKEN.encode() in blob or TOKEN in headers:
        raise AssertionError("the response contains the API token")
    return True


CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance,
          response_headers_conformance]


@pytest.fixture(scope="module")
def fuzz_server(server_factory, authors_artifact_path):  # noqa: ANN001
    # plan_workers=0: rollouts in the server process (the fuzz cases are small; no worker start-up)
    return server_factory(default_model=authors_artifact_path, plan_workers=0, training_max_epochs=2)


def test_schemathesis_all_operations(fuzz_server) -> None:  # noqa: ANN001
    schema = schemathesis.openapi.from_url(fuzz_server.base_url + "/openapi.json")
    operations = [r.ok() for r in schema.get_all_operations()]
    labels = {op.label for op in operations}
    assert len(labels) >= 25, sorted(labels)  # every route is in the document (guards against a lost router)
    counts: Counter[str] = Counter()
    statuses: Counter[int] = Counter()
    failures: dict[str, str] = {}
    t0 = time.monotonic()
    def fuzz(op, mode):  # noqa: ANN001, ANN202 - binds this operation's label in the test below
        @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate])
        @given(case=op.as_strategy(generation_mode=mode))
        def run(case) -> None:  # noqa: ANN001
            counts[op.label] += 1
            response = case.call_and_validate(headers=fuzz_server.auth, checks=CHECKS,
                                              additional_checks=[no_token_in_response], timeout=60)
            statuses[response.status_code] += 1

        return run

    for op in operations:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            try:
                fuzz(op, mode)()
            except Unsatisfiable:
                pass  # no parameters to make invalid (e.g. GET /healthz in negative mode)
            except Exception as exc:  # collect every operation's minimal failing case, then report all
                failures[f"{op.label} [{mode.value}]"] = str(exc)[:3000]
        assert time.monotonic() - t0 < TIME_BUDGET_S, f"fuzzing exceeded {TIME_BUDGET_S} s: {dict(counts)}"
    total = sum(counts.values())
    print(f"\nschemathesis: {total} cases over {len(counts)} operations in {time.monotonic() - t0:.1f} s; "
          f"statuses {dict(sorted(statuses.items()))}")
    assert not failures, "\n\n".join(f"== {k}\n{v}" for k, v in failures.items())
    assert total >= MIN_CASES, f"only {total} cases generated: {dict(counts)}"
    assert not any(500 <= s < 600 for s in statuses)
    # the service answered more than errors: valid requests got through
    assert sum(n for s, n in statuses.items() if 200 <= s < 300) > 50, statuses
