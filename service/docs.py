"""``/docs`` (Swagger UI) and ``/redoc`` (ReDoc) from assets packaged with the service (``service/static``,
vendored from npm: see its README), so the pages load without reaching any CDN."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parent / "static"
STATIC_URL = "/static"
FAVICON = f"{STATIC_URL}/swagger-ui/favicon-32x32.png"


def add_docs(app: FastAPI) -> None:
    """Mount the assets at ``/static`` and add the two pages (for an app built with ``docs_url=None,
    redoc_url=None``); none of them is part of the OpenAPI schema or needs the API key."""
    app.mount(STATIC_URL, StaticFiles(directory=STATIC_DIR), name="static")
    title = f"{app.title} API"

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=app.openapi_url, title=title,
                                   swagger_js_url=f"{STATIC_URL}/swagger-ui/swagger-ui-bundle.js",
                                   swagger_css_url=f"{STATIC_URL}/swagger-ui/swagger-ui.css",
                                   swagger_favicon_url=FAVICON, oauth2_redirect_url="/docs/oauth2-redirect",
                                   swagger_ui_parameters={"validatorUrl": None})  # no online validator badge

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=app.openapi_url, title=title,
                              redoc_js_url=f"{STATIC_URL}/redoc/redoc.standalone.js", redoc_favicon_url=FAVICON,
                              with_google_fonts=False)
