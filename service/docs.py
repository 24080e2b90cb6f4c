"""``/docs`` (Swagger UI), ``/redoc`` (ReDoc) and the schema they show, ``/openapi.json``, with assets packaged
with the service (``service/static``, vendored from npm: see its README), so the pages load without reaching
any CDN. When an API key is set, the two pages and the schema need it (header ``X-API-Key``) as the API
does; the static assets, which hold nothing of the service's, do not."""

from __future__ import annotations

from pathlib import Path

from fastapi import Depends, FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from service.deps import require_api_key

STATIC_DIR = Path(__file__).resolve().parent / "static"
STATIC_URL = "/static"
FAVICON = f"{STATIC_URL}/swagger-ui/favicon-32x32.png"
OPENAPI_URL = "/openapi.json"


def service_openapi(app: FastAPI) -> dict:
    """FastAPI's schema of ``app`` (built once), saying what this server asks for: the API key's security
    requirement and its 401 where a key is set (none where not), and everywhere the 403 of a browser origin
    that is not allowed (``service.security``)."""
    if app.openapi_schema is None:
        schema = FastAPI.openapi(app)
        keyed = bool(app.state.settings.api_keys())
        if not keyed:
            schema.get("components", {}).pop("securitySchemes", None)
        for operations in schema.get("paths", {}).values():
            for operation in operations.values():
                responses = operation.setdefault("responses", {})
                if not keyed:
                    operation.pop("security", None)
                elif "security" in operation:
                    responses.setdefault("401", _error_response("missing or wrong API key (header X-API-Key)"))
                responses.setdefault("403", _error_response("a browser page of an origin that is not allowed"))
    return app.openapi_schema


def _error_response(description: str) -> dict:
    return {"description": description,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}}}


def add_docs(app: FastAPI) -> None:
    """Mount the assets at ``/static`` and add the schema and the two pages (for an app built with
    ``docs_url=None, redoc_url=None, openapi_url=None``); none of them is part of the OpenAPI schema."""
    app.mount(STATIC_URL, StaticFiles(directory=STATIC_DIR), name="static")
    title = f"{app.title} API"
    keyed = [Depends(require_api_key)]

    app.openapi = lambda: service_openapi(app)

    @app.get(OPENAPI_URL, include_in_schema=False, dependencies=keyed)
    def openapi() -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/docs", include_in_schema=False, dependencies=keyed)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=OPENAPI_URL, title=title,
                                   swagger_js_url=f"{STATIC_URL}/swagger-ui/swagger-ui-bundle.js",
                                   swagger_css_url=f"{STATIC_URL}/swagger-ui/swagger-ui.css",
                                   swagger_favicon_url=FAVICON, oauth2_redirect_url="/docs/oauth2-redirect",
                                   swagger_ui_parameters={"validatorUrl": None})  # no online validator badge

    @app.get("/docs/oauth2-redirect", include_in_schema=False, dependencies=keyed)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False, dependencies=keyed)
    def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=OPENAPI_URL, title=title,
                              redoc_js_url=f"{STATIC_URL}/redoc/redoc.standalone.js", redoc_favicon_url=FAVICON,
                              with_google_fonts=False)
