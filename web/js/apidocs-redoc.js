// Starts the vendored ReDoc on the service's OpenAPI document (served at /redoc).
Redoc.init("/openapi.json", {}, document.getElementById("redoc"));
