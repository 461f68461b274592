"""Schemathesis against the console's OpenAPI: no 5xx, every answer a documented status and
content type matching its schema, valid and invalid data alike; the control loop keeps
ticking afterwards.

Bounded: a fixed number of derandomised examples per operation and generation mode (the whole
run stays well under 60 s). Figures are logged (``-o log_cli=true --log-cli-level=INFO``).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from typing import Any

import httpx
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.core.result import Err
from schemathesis.specs.openapi import checks as oa_checks

logger = logging.getLogger(__name__)

EXAMPLES = 20
"""Examples per operation and generation mode."""

# Asked of every answer. ``positive_data_acceptance`` (valid data must get 2xx) is left out on
# purpose: valid data may meet a state that refuses it with a documented 409 or 422 (a trial
# id that does not exist, an unstable design, a plant change on a serial hand), which is
# correct behaviour; ``not_a_server_error`` is asserted directly.
LEASE_OPERATION = "POST /api/operator/lease"
LEASE_HEADER = "X-Myohand-Lease"

CHECKS = [
    oa_checks.status_code_conformance,
    oa_checks.content_type_conformance,
    oa_checks.response_schema_conformance,
]


def test_every_answer_is_documented_and_never_5xx(live_server: Any) -> None:
    schema = schemathesis.openapi.from_url(f"{live_server.base}/openapi.json")
    ticks_before = live_server.ticks()
    statuses: Counter[int] = Counter()
    failures: list[str] = []
    leases: list[str] = []  # granted to the fuzz: given back at the end for the next tests
    operations = 0
    for result in schema.get_all_operations():
        if isinstance(result, Err):
            failures.append(f"invalid operation in the OpenAPI document: {result.err()}")
            continue
        operation = result.ok()
        operations += 1
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

            @settings(
                max_examples=EXAMPLES,
                deadline=None,
                derandomize=True,
                database=None,
                suppress_health_check=list(HealthCheck),
            )
            @given(case=operation.as_strategy(generation_mode=mode))
            def run(case: Any) -> None:
                response = case.call(base_url=live_server.base, timeout=10)
                statuses[response.status_code] += 1
                assert response.status_code < 500, response.text[:300]
                if response.status_code == 200 and case.operation.label == LEASE_OPERATION:
                    leases.append(response.json()["lease_id"])
                case.validate_response(response, checks=CHECKS)

            try:
                run()
            except Unsatisfiable:
                continue  # no invalid request exists (an operation without parameters)
            except (Exception, BaseExceptionGroup) as exc:  # report every operation's failure
                failures.append(f"{operation.label} [{mode.value}]: {exc!s:.600}")
    for lease in leases:  # the last one granted may still be held
        httpx.delete(f"{live_server.base}/api/operator/lease", headers={LEASE_HEADER: lease})
    requests = sum(statuses.values())
    logger.info(
        "schemathesis: %d operations, %d requests, statuses %s",
        operations,
        requests,
        dict(sorted(statuses.items())),
    )
    assert operations >= 8 and requests >= operations * 2
    # The loop kept ticking through the fuzz and after it.
    health = live_server.health()
    assert health["status"] == "ok" and health["loop"]["running"] is True
    assert health["loop"]["ticks"] > ticks_before
    time.sleep(0.3)
    assert live_server.ticks() > health["loop"]["ticks"] + 100  # ~300 ticks at 1 kHz
    assert live_server.alive
    assert not failures, "\n".join(failures)


EDGE_REQUESTS = [
    ("PUT", "/api/controller", {"epsilon": 10.0, "rho": 1e-300}),
    ("PUT", "/api/controller", {"epsilon": 1e-300, "rho": 0.015}),
    ("PUT", "/api/controller", {"epsilon": 5e-324, "rho": 5e-324}),
    ("PUT", "/api/controller", {"epsilon": 10.0, "rho": 10.0}),
    ("PUT", "/api/controller", {"epsilon": 0.00408, "rho": 1e-9}),
    ("PUT", "/api/emg", {"level": 5e-324}),
    ("PUT", "/api/emg", {"level": 2.0}),
    ("PUT", "/api/object", {"kind": "rigid", "stiffness_nmm_per_rad": 1e7, "contact_rad": 0.0}),
    ("PUT", "/api/object", {"kind": "sponge", "stiffness_nmm_per_rad": 5e-324}),
    ("PUT", "/api/plant", {"k_scale": 5e-324, "c_scale": 100.0}),
    ("PUT", "/api/plant", {"k_scale": 100.0, "c_scale": 5e-324}),
]
"""Extremes inside the documented ranges (denormals, bounds), which random examples rarely
hit; each must get a documented 2xx/4xx, never a 5xx."""


def test_edge_values_inside_the_documented_ranges(live_server: Any) -> None:
    base = live_server.base
    # The fuzz gives back the leases it was granted (POST /api/operator/lease is fuzzed
    # too); one it could not (e.g. handed over) cannot be taken without a token: it expires.
    deadline = time.monotonic() + 60.0
    lease = httpx.post(f"{base}/api/operator/lease", json={"client_id": "edge-test"})
    while lease.status_code == 409 and time.monotonic() < deadline:
        time.sleep(0.5)
        lease = httpx.post(f"{base}/api/operator/lease", json={"client_id": "edge-test"})
    headers = {"X-Myohand-Lease": lease.json()["lease_id"]}
    answers = []
    for method, path, body in EDGE_REQUESTS:
        # A connection per request: a 5xx may close a kept-alive one.
        r = httpx.request(method, f"{base}{path}", json=body, headers=headers, timeout=30.0)
        health = live_server.health()
        answers.append((method, path, body, r.status_code, r.text[:120], health["safety"]["cause"]))
    # Leave the console as it was for the other tests.
    for method, path, body in (
        ("PUT", "/api/controller", {"epsilon": 0.00408, "rho": 0.015}),
        ("PUT", "/api/object", {"kind": "sponge"}),
        ("PUT", "/api/plant", {"k_scale": 1.0, "c_scale": 1.0}),
        ("POST", "/api/reset", None),
        ("DELETE", "/api/operator/lease", None),
    ):
        httpx.request(method, f"{base}{path}", json=body, headers=headers, timeout=30.0)
    assert all(a[3] != 409 for a in answers), answers
    server_errors = [a for a in answers if a[3] >= 500]
    assert not server_errors, "\n".join(map(str, server_errors))
    # A request the API accepts must not break the loop's tick (tick_errors stay 0).
    health = live_server.health()
    assert health["loop"]["running"] is True
    assert health["loop"]["tick_errors"] == 0, answers
