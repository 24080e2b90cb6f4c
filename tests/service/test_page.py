"""``GET /`` and ``GET /app`` serve the browser page (service/static/app): one HTML, no API key needed, a
Content-Security-Policy that keeps it to its own origin, assets the service serves and the wheel ships, a
label for every control, and the key sent as header and subprotocol, never in a URL. The page itself runs in
Chromium in tests/browser."""

from __future__ import annotations

import fnmatch
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest

from service.routers.page import PAGE_DIR

ROOT = Path(__file__).resolve().parents[2]
ABSOLUTE_URL = re.compile(r"""["'`](?:https?:)?//[\w.-]+""")  # a URL literal that names a host
CONTROLS = ("input", "select", "textarea", "button")


class _Page(HTMLParser):
    """The ids, the asset references and the controls (with how each is labelled) of an HTML page."""

    def __init__(self) -> None:
        super().__init__()
        self.ids, self.assets, self.label_for, self.controls = set(), [], set(), []
        self._open = []  # stack of open labels and buttons: [tag, attrs, text]

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if "id" in attrs:
            self.ids.add(attrs["id"])
        self.assets += [attrs[a] for a in ("src", "href") if a in attrs]
        if tag == "label" and "for" in attrs:
            self.label_for.add(attrs["for"])
        if tag in CONTROLS and attrs.get("type") != "hidden":
            in_label = any(t == "label" for t, _, _ in self._open)
            self.controls.append([tag, attrs, "", in_label])
        if tag in ("label", "button"):
            self._open.append((tag, attrs, self.controls[-1] if tag == "button" else None))

    def handle_endtag(self, tag):
        if self._open and self._open[-1][0] == tag:
            self._open.pop()

    def handle_data(self, data):
        for tag, _, control in self._open:
            if tag == "button":
                control[2] += data.strip()


def parsed_page(text: str) -> _Page:
    page = _Page()
    page.feed(text)
    return page


def unlabelled(page: _Page) -> list[dict]:
    """The attributes of each control with no name: a button without text or ``aria-label``, a field without
    a ``<label for>``, an enclosing ``<label>`` or an ``aria-label``."""
    return [attrs for tag, attrs, text, in_label in page.controls
            if not (attrs.get("aria-label") or (text if tag == "button" else in_label or attrs.get("id") in
                                                page.label_for))]


def test_root_and_app_serve_the_page_without_the_api_key(make_client):
    client = make_client(api_key="k")
    root, app = client.get("/"), client.get("/app")
    assert root.status_code == app.status_code == 200 and root.text == app.text
    assert root.headers["content-type"].startswith("text/html")
    csp = root.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "connect-src 'self'" in csp
    assert client.get("/v1/model").status_code == 401  # the API itself still needs the key


def test_the_page_loads_only_its_own_assets(client):
    page = parsed_page(client.get("/app").text)
    assert sorted(page.assets) == ["static/app/app.css", "static/app/app.js"]  # relative: works under a prefix
    for asset, kind in zip(sorted(page.assets), ("text/css", "javascript")):
        response = client.get("/" + asset)
        assert response.status_code == 200 and kind in response.headers["content-type"], asset
    for name in ("index.html", "app.js", "app.css"):
        assert not ABSOLUTE_URL.findall((PAGE_DIR / name).read_text()), name  # nothing from a CDN


def test_every_control_has_a_label_and_every_id_the_script_uses_exists():
    page = parsed_page((PAGE_DIR / "index.html").read_text())
    assert len(page.controls) >= 10 and unlabelled(page) == []
    script = (PAGE_DIR / "app.js").read_text()
    ids = re.findall(r'"([a-z][a-z-]*)"', re.search(r"for \(const id of \[(.*?)\]\)", script, re.DOTALL)[1])
    assert ids and set(ids) <= page.ids, set(ids) - page.ids


def test_the_label_check_sees_an_unlabelled_control():
    page = parsed_page('<label for="a">A</label><input id="a"><input id="b"><label>C <select id="c"></select>'
                       '</label><button>Go</button><button id="d"></button>')
    assert [attrs["id"] for attrs in unlabelled(page)] == ["b", "d"]


def test_the_page_sends_the_key_as_header_and_subprotocol_never_in_the_url():
    script = (PAGE_DIR / "app.js").read_text()
    assert '"X-API-Key": apiKey' in script and '["echotrack", `key.${apiKey}`]' in script
    assert "api_key" not in script


def test_the_page_stays_out_of_the_openapi_schema(client):
    assert not {"/", "/app"} & set(client.get("/openapi.json").json()["paths"])


def test_the_wheel_ships_the_page():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["service"]
    files = [p.relative_to(ROOT / "service").as_posix() for p in PAGE_DIR.iterdir()]
    assert {"static/app/index.html", "static/app/app.js", "static/app/app.css"} <= set(files)
    assert all(any(fnmatch.fnmatch(f, g) for g in globs) for f in files), (files, globs)
