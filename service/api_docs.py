"""``/docs``: Swagger UI from files vendored in the package (``service/static/swagger-ui``), so the
API documentation works on an offline booth PC and no request leaves the machine. ReDoc, which
FastAPI would load from a CDN, is not offered."""

from __future__ import annotations

from importlib import resources

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

DOCS_PATH = "/docs"
ASSETS_PATH = "/docs-assets"
ASSETS_PACKAGE, ASSETS_FOLDER = "service", "static/swagger-ui"
# validatorUrl: Swagger UI would otherwise send the document's URL to validator.swagger.io for a badge
SWAGGER_PARAMETERS = {"validatorUrl": None, "persistAuthorization": False}


def add_api_docs(app: FastAPI) -> None:
    """Serve Swagger UI at ``/docs`` over ``app``'s OpenAPI document, with its assets beside it."""
    folder = resources.files(ASSETS_PACKAGE).joinpath(ASSETS_FOLDER)
    app.mount(ASSETS_PATH, StaticFiles(directory=str(folder)), name="docs-assets")

    async def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json", title=f"{app.title}: API",
            swagger_js_url=f"{ASSETS_PATH}/swagger-ui-bundle.js", swagger_css_url=f"{ASSETS_PATH}/swagger-ui.css",
            swagger_favicon_url=f"{ASSETS_PATH}/favicon-32x32.png", swagger_ui_parameters=SWAGGER_PARAMETERS,
        )

    app.add_api_route(DOCS_PATH, swagger_ui, methods=["GET"], include_in_schema=False)
