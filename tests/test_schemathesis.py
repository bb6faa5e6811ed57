"""Schemathesis over the OpenAPI schema (issue 12, "Figures"): property-based requests, generated
from the schema itself, against every operation of the app with accounts on (a logged-in admin's
API token): no answer may be a 5xx and every status must be one the schema documents.

The examples per operation are bounded (:data:`EXAMPLES`, derandomised, so every run sends the same
requests) to keep the run near a minute; ``benchmarks/bench_schemathesis.py`` runs more and prints
the figures recorded in docs/limits.md.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error, status_code_conformance

from odoviz_server.app import create_app
from odoviz_server.auth.store import UserStore, users_path
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

EXAMPLES = 10


def kitti_text(n: int) -> str:
    return "".join(f"1.000000e+00 0.000000e+00 0.000000e+00 {i:.6e} 0.000000e+00 1.000000e+00 0.000000e+00 "
                   f"0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 {2 * i:.6e}\n" for i in range(n))


def build_app(base: Path) -> tuple[object, str]:
    """(the app with accounts on and a small data root, an admin's API token)."""
    root, state = base / "data", base / "state"
    (root / "kitti" / "poses").mkdir(parents=True)
    (root / "kitti" / "poses" / "00.txt").write_text(kitti_text(20))
    users = UserStore(users_path(state))
    users.add("ann", "correct horse battery", "admin")
    _, token = users.create_token("ann", "schemathesis")
    users.close()
    app = create_app(Settings(data_root=root, state_dir=state, auth="password"), build_registry(use_entry_points=False))
    return app, token


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, str]:
    return build_app(tmp_path_factory.mktemp("schemathesis"))


@pytest.fixture(scope="module")
def api_schema(served: tuple[object, str]) -> schemathesis.BaseSchema:
    app, token = served
    return schemathesis.openapi.from_asgi("/openapi.json", app, headers={"Authorization": f"Bearer {token}"})


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
def test_no_server_errors_and_no_undocumented_statuses(case: schemathesis.Case, served: tuple[object, str]) -> None:
    _, token = served
    case.call_and_validate(headers={"Authorization": f"Bearer {token}"},
                           checks=[not_a_server_error, status_code_conformance])
