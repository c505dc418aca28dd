"""Swagger UI (``/docs``) and ReDoc (``/redoc``) served from the package, never from a CDN.

A therapy-room PC often has no internet, and FastAPI's default pages load their scripts from
jsDelivr and a favicon from fastapi.tiangolo.com. The same files ship in the pinned
``fastapi-offline`` wheel (Swagger UI 5.x, which renders OpenAPI 3.1, and ReDoc); we serve them
under ``/docs/assets/`` through our own routes, so the login gate covers them like the rest of
the API. Only the four known files are served: no path from the request touches the disk.
"""

from __future__ import annotations

import importlib.resources
import logging
from functools import lru_cache

from fastapi import FastAPI, HTTPException
from fastapi.openapi.docs import (get_redoc_html, get_swagger_ui_html,
                                  get_swagger_ui_oauth2_redirect_html)
from fastapi.responses import HTMLResponse, Response

logger = logging.getLogger(__name__)

ASSETS_PREFIX = "/docs/assets"
_ASSET_TYPES = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "redoc.standalone.js": "text/javascript; charset=utf-8",
    "favicon.png": "image/png",
}
_OAUTH2_REDIRECT = "/docs/oauth2-redirect"


@lru_cache(maxsize=None)
def asset_bytes(name: str) -> bytes:
    """One vendored file, read once (about 2.8 MB for all four)."""
    if name not in _ASSET_TYPES:
        raise KeyError(name)
    return importlib.resources.files("fastapi_offline").joinpath("static", name).read_bytes()


def mount_api_docs(app: FastAPI, *, title: str) -> None:
    """Add ``/docs``, ``/redoc`` and their assets to ``app`` (built with ``docs_url=None,
    redoc_url=None``). The pages are left out of the OpenAPI schema they display."""
    openapi_url = app.openapi_url or "/openapi.json"

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url, title=f"{title} API",
            swagger_js_url=f"{ASSETS_PREFIX}/swagger-ui-bundle.js",
            swagger_css_url=f"{ASSETS_PREFIX}/swagger-ui.css",
            swagger_favicon_url=f"{ASSETS_PREFIX}/favicon.png",
            oauth2_redirect_url=_OAUTH2_REDIRECT,
            # Swagger UI would otherwise fetch a badge from validator.swagger.io.
            swagger_ui_parameters={"validatorUrl": None})

    @app.get(_OAUTH2_REDIRECT, include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=openapi_url, title=f"{title} API",
                              redoc_js_url=f"{ASSETS_PREFIX}/redoc.standalone.js",
                              redoc_favicon_url=f"{ASSETS_PREFIX}/favicon.png",
                              with_google_fonts=False)

    @app.get(ASSETS_PREFIX + "/{name}", include_in_schema=False)
    def docs_asset(name: str) -> Response:
        try:
            body = asset_bytes(name)
        except KeyError:
            raise HTTPException(status_code=404, detail=f"no docs asset {name!r}") from None
        # The files change only with the pinned wheel: let the browser keep them a day.
        return Response(body, media_type=_ASSET_TYPES[name],
                        headers={"Cache-Control": "private, max-age=86400"})
