"""The OpenAPI schema matches the service's behaviour (issue 44, item 10): every error, Starlette's own
included (a malformed multipart body, an unknown path, a method a route does not take), comes in the one
format {"error": {"code", "message"}}; and schemathesis, with all of its checks, passes over more than a
thousand generated requests (scripts/schemathesis_check.sh, run here with fewer examples per operation)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCHEMATHESIS = ROOT / ".venv" / "bin" / "schemathesis"


def _error(response, status: int, code: str) -> None:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and body["error"]["code"] == code and body["error"]["message"], body


@pytest.mark.parametrize("path", ["/v1/queries", "/v1/track"])
def test_a_malformed_multipart_body_gets_the_service_error_format(client, path):
    _error(client.post(path, headers={"content-type": "multipart/form-data; boundary=xx"}, content=b"garbage"),
           400, "bad_request")
    _error(client.post(path, headers={"content-type": "multipart/form-data"}, content=b"--x\r\n"),
           400, "bad_request")


def test_starlettes_own_errors_get_the_service_error_format(client):
    _error(client.get("/no/such/path"), 404, "not_found")
    response = client.put("/v1/queries")
    _error(response, 405, "method_not_allowed")
    assert response.headers["allow"] == "POST"
    _error(client.post("/v1/queries", data={"audio": "a string, not a file"}), 422, "invalid_request")


def test_the_schema_documents_the_key_only_when_one_is_set(make_client):
    keyless = make_client().get("/openapi.json").json()
    assert "securitySchemes" not in keyless.get("components", {})
    assert all("security" not in op for ops in keyless["paths"].values() for op in ops.values())
    keyed = make_client(api_key="k").get("/openapi.json", headers={"X-API-Key": "k"}).json()
    scheme = keyed["components"]["securitySchemes"]["APIKey"]
    assert (scheme["type"], scheme["in"], scheme["name"]) == ("apiKey", "header", "X-API-Key")
    model = keyed["paths"]["/v1/model"]["get"]
    assert model["security"] == [{"APIKey": []}] and "401" in model["responses"] and "403" in model["responses"]
    assert "security" not in keyed["paths"]["/healthz"]["get"]
    created = keyed["paths"]["/v1/queries"]["post"]["responses"]["201"]
    assert created["links"]["DeleteQuery"]["operationId"] == "delete_query"
    assert "400" in keyed["paths"]["/v1/queries"]["post"]["responses"]


@pytest.mark.skipif(not SCHEMATHESIS.exists() or shutil.which("bash") is None, reason="schemathesis (dev extra)")
def test_schemathesis_with_all_checks_passes_over_a_thousand_requests():
    out = subprocess.run(["bash", str(ROOT / "scripts" / "schemathesis_check.sh")], cwd=ROOT, capture_output=True,
                         text=True, timeout=600, env={"EXAMPLES": "35", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stdout[-5000:] + out.stderr[-2000:]
    total = int(re.search(r"schemathesis: (\d+) generated test cases, all checks passed", out.stdout).group(1))
    assert total >= 1000, out.stdout
