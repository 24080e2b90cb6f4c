"""/docs and /redoc work offline: their pages reference only assets the service itself serves."""

from __future__ import annotations

import re

import pytest

ASSET = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)["']""")


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_load_their_assets_from_the_service(make_client, page):
    client = make_client(api_key="k")  # the pages need the key as the API does; their assets do not
    assert client.get(page).status_code == 401 and client.get("/openapi.json").status_code == 401
    client.headers["X-API-Key"] = "k"
    html = client.get(page)
    assert html.status_code == 200 and "text/html" in html.headers["content-type"]
    assert "http://" not in html.text and "https://" not in html.text and "//cdn" not in html.text
    assets = ASSET.findall(html.text)
    script = [a for a in assets if a.endswith(".js")]
    assert len(script) == 1 and script[0].startswith("/static/"), assets
    for asset in assets:
        response = client.get(asset, headers={"X-API-Key": ""})
        assert response.status_code == 200 and len(response.content) > 100, asset
    assert client.get("/openapi.json").status_code == 200  # what the pages load next


def test_the_docs_routes_stay_out_of_the_openapi_schema(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert not {"/docs", "/redoc", "/docs/oauth2-redirect"} & set(paths)
    assert all(not p.startswith("/static") for p in paths)
