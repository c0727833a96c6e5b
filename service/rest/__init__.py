"""The REST adapter (FastAPI): thin handlers over service.core, one router per resource.

    app.py            create_app: the routers, the error handlers, the middleware, the OpenAPI document
    localize.py       POST /v1/localize
    sessions.py       /v1/sessions
    models.py         /v1/models, /v1/regions:resolve
    ops.py            /healthz, /readyz, /metrics
    operator_page.py  the operator page (/, /ui) and its routes (/v1/tracks, preview.png, /v1/localize:video)
    deps.py           what handlers are given: the core (from app.state) and the request's principal
    middleware.py     AuthFirst (the one key check, before any body is read), BodyLimit, SecurityHeaders, RequestCount
    inputs.py         request bodies, path and query parameters, multipart frames
    encode.py         the answers' JSON; schema.py says what it is, for the OpenAPI document
    errors.py         the error answers and the exception handlers
"""

__all__: list[str] = []
