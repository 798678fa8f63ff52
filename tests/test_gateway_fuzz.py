"""Fuzz the gateway's HTTP API from its own OpenAPI schema (schemathesis): whatever the input,
valid or not, the gateway answers without a server error, and every answer carries the security headers."""

import tempfile
from pathlib import Path

import numpy as np
import schemathesis
from helpers import RecordingLinks
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from fewhug.bus.codec import LabelRequest
from fewhug.config import GatewayConfig
from fewhug.labeller_gateway.app import SECURITY_HEADERS, create_app
from fewhug.labeller_gateway.intake import QuestionIntake
from fewhug.labeller_gateway.store import LabelStore

_dir = Path(tempfile.mkdtemp(prefix="fewhug-fuzz-"))
store = LabelStore(_dir / "labels.sqlite")
store.add_invite("fuzz-invite")
intake = QuestionIntake(store, image_px=32)
for i in range(20):
    intake.add(LabelRequest(f"q{i}", "four_rooms", np.array([0.25, 0.25], np.float32),
                            np.array([0.4, -0.4], np.float32), np.array([0.4, 0.2], np.float32), selector_version=0))

FUZZ_ACTORS = [{"actor_id": "actor-0", "state": "running", "control_hz": 20.0, "target_hz": 20.0, "late_steps": 0}]
SESSION = store.join("user-fuzz", "invite", {}, "fuzz-invite", preview=False)
HEADERS = {"Authorization": f"Bearer {SESSION}"}
ADMIN = {"Authorization": "Bearer admin-token"}
# a fuzzed token rotation hands the new token on, so the admin endpoints after it are fuzzed past the 401
# (the fuzzer targets the HTTP layer: the bus stands in, and has its own tests)
links = RecordingLinks(FUZZ_ACTORS, versions={"versions": [0, 1], "active": 1, "pinned": False})
app = create_app(GatewayConfig(rate_per_s=1e6, rate_burst=10**6), store, intake, "admin-token", "instructions",
                 links=links, on_admin_token=lambda token: ADMIN.update(Authorization=f"Bearer {token}"))

# The event stream never ends by design; it has its own tests.
schema = schemathesis.openapi.from_asgi("/openapi.json", app).exclude(path="/api/events")


def security_headers(ctx, response, case) -> None:
    missing = {k for k, v in SECURITY_HEADERS.items() if response.headers.get(k.lower(), [None])[0] != v}
    assert not missing, f"{case.method} {case.path} -> {response.status_code} without {sorted(missing)}"


@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_input_causes_a_server_error(case):
    headers = ADMIN if case.path.startswith("/admin") else HEADERS
    case.call_and_validate(headers={**headers, **(case.headers or {})}, checks=[not_a_server_error, security_headers])
