"""The API documentation pages, served from the package (no CDN): Swagger UI at ``/docs`` and
ReDoc at ``/redoc``, both reading ``/openapi.json``.

Their scripts are the vendored ``web/vendor/swaggerui`` and ``web/vendor/redoc`` (licences
beside them), started by ``web/js/apidocs-swagger.js`` and ``web/js/apidocs-redoc.js`` so the
pages hold no inline script and satisfy :data:`progvalve_server.headers.DOCS_CSP`.
"""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

from progvalve_server.headers import DOCS_CSP

router = APIRouter(include_in_schema=False)

_HEAD = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>progvalve API - {what}</title>
<link rel="icon" href="data:,">
{styles}</head>
"""
SWAGGER_PAGE = (
    _HEAD.format(
        what="Swagger UI",
        styles='<link rel="stylesheet" href="/ui/vendor/swaggerui/swagger-ui.css">\n',
    )
    + """<body>
<div id="swagger-ui"></div>
<script src="/ui/vendor/swaggerui/swagger-ui-bundle.js"></script>
<script src="/ui/js/apidocs-swagger.js"></script>
</body>
</html>
"""
)
REDOC_PAGE = (
    _HEAD.format(what="ReDoc", styles="")
    + """<body>
<div id="redoc"></div>
<script src="/ui/vendor/redoc/redoc.standalone.js"></script>
<script src="/ui/js/apidocs-redoc.js"></script>
</body>
</html>
"""
)
HEADERS = {"Content-Security-Policy": DOCS_CSP, "Cache-Control": "no-cache"}


@router.get("/docs")
async def swagger_ui() -> HTMLResponse:
    return HTMLResponse(SWAGGER_PAGE, headers=HEADERS)


@router.get("/redoc")
async def redoc() -> HTMLResponse:
    return HTMLResponse(REDOC_PAGE, headers=HEADERS)
