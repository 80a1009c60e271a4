"""The HTTP API (FastAPI; OpenAPI at ``/docs``) and the operator page at ``/``.

Every error is ``{"error": "<one line>"}``: bad input 400 (413 for an upload over ``max_upload_mb``, 404 for an
unknown id or file, 422 for a malformed JSON body, 401 without the bearer token), a device failure 503; a 500 only
for a bug. The heavy work runs in the thread pool, so requests are answered concurrently."""

from __future__ import annotations

import hmac
import json
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from cellsight import __version__
from cellsight.core.errors import CellsightError, InputError, UsageError
from cellsight.service.store import CELLS, FRAME_FILES, RESULT, NotFound
from cellsight.service.vision import ServiceConfig, VisionService

STATIC = Path(__file__).parent / "static"
FORM_FIELDS = ("rgb", "depth", "camera", "rack", "product", "handeye")
OPEN_PATHS = ("/healthz",)


class TooLarge(InputError):
    pass


def _json(doc: dict[str, Any]) -> Response:
    """A result document as JSON, serialised once with json.dumps (FastAPI's encoder walks every value in Python:
    tens of ms for a plan's masks)."""
    return Response(json.dumps(doc), media_type="application/json")


def _one_line(text: Any) -> str:
    return " ".join(str(text).split()) or "error"


def _status(e: Exception) -> int:
    if isinstance(e, NotFound):
        return 404
    if isinstance(e, TooLarge):
        return 413
    if isinstance(e, (InputError, UsageError)):
        return 400
    return 503 if getattr(e, "exit_code", 0) == 4 else 400  # HardwareError: the device, not the request


class Rename(BaseModel):
    name: str


class Merge(BaseModel):
    keep: int
    drop: int


DRAIN_BYTES = 256 << 20  # an over-limit upload up to this size is read (and dropped) so the client gets its 413


async def _drain(request: Request, seen: int) -> None:
    """Read and drop the rest of an over-limit body (up to ``DRAIN_BYTES``), so that a client still sending is not
    cut off with a broken pipe before it can read the 413; beyond that the connection is closed mid-upload."""
    async for chunk in request.stream():
        seen += len(chunk)
        if seen > DRAIN_BYTES:
            break


async def _body(request: Request, limit: int) -> bytes:
    """The request body, refused with 413 beyond ``limit`` bytes (by Content-Length, or while streaming)."""
    mib = f"{limit / (1 << 20):g} MiB"
    n = request.headers.get("content-length")
    if n is not None and n.isdigit() and int(n) > limit:
        if int(n) <= DRAIN_BYTES:
            await _drain(request, 0)
        raise TooLarge(f"upload of {int(n)} bytes exceeds --max-upload-mb ({mib})")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            await _drain(request, size)
            raise TooLarge(f"upload exceeds --max-upload-mb ({mib})")
        chunks.append(chunk)
    return b"".join(chunks)


async def _frame_request(request: Request, limit: int) -> tuple[dict[str, bytes], bool]:
    """(uploaded files by field, capture?) from a multipart form or a JSON ``{"capture": true}`` body."""
    body = await _body(request, limit)
    ctype = request.headers.get("content-type", "")
    if ctype.startswith("application/json") or (not ctype and body.strip().startswith(b"{")):
        try:
            d = json.loads(body or b"{}")
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            raise InputError("body is not valid JSON") from None
        if not isinstance(d, dict) or d.get("capture") is not True:
            raise InputError('a JSON body must be {"capture": true}; upload files as multipart/form-data')
        return {}, True
    if not ctype.startswith("multipart/form-data"):
        raise InputError("send multipart/form-data with files rgb, depth, camera (or JSON {\"capture\": true})")
    request._body = body  # the form parser reads the (size-checked) body from here
    try:
        form = await request.form(max_files=len(FORM_FIELDS), max_fields=len(FORM_FIELDS))
    except Exception as e:  # starlette's MultiPartException / a malformed boundary
        raise InputError(f"malformed multipart form ({_one_line(e)})") from None
    files: dict[str, bytes] = {}
    try:
        for key, value in form.multi_items():
            if key not in FORM_FIELDS:
                raise InputError(f"unknown form field {key!r} (expected {', '.join(FORM_FIELDS)})")
            files[key] = await value.read() if hasattr(value, "read") else str(value).encode()
    finally:
        await form.close()  # the parser's spooled temp files
    return files, False


def create_app(config: ServiceConfig, service: VisionService | None = None) -> FastAPI:
    """The FastAPI app over a ``VisionService`` (made from ``config`` unless given)."""
    svc = service or VisionService(config)
    limit = int(config.max_upload_mb * (1 << 20))

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        svc.close()

    app = FastAPI(title="cellsight vision server", version=__version__, lifespan=lifespan,
                  description="Tube racks, HDD disassembly and camshaft depalletizing over HTTP; the same JSON the "
                              "CLI writes, plus the stored result's id.")
    app.state.service = svc
    _errors(app)
    _auth(app, config.token)
    _frame_routes(app, svc, limit)
    _result_routes(app, svc)
    _type_routes(app, svc)
    if STATIC.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> Any:
        index = STATIC / "index.html"
        if not index.is_file():
            raise NotFound("the operator page is not installed")
        return FileResponse(index, media_type="text/html")

    @app.get("/healthz")
    def healthz() -> dict[str, Any]:
        return {"status": "ok", "version": __version__}

    return app


def _errors(app: FastAPI) -> None:
    @app.exception_handler(CellsightError)
    async def cellsight_error(request: Request, e: CellsightError) -> JSONResponse:
        return JSONResponse({"error": _one_line(e)}, status_code=_status(e))

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, e: RequestValidationError) -> JSONResponse:
        errs = e.errors()
        where = ".".join(str(x) for x in errs[0].get("loc", ())) if errs else "body"
        msg = errs[0].get("msg", "invalid") if errs else "invalid"
        return JSONResponse({"error": _one_line(f"{where}: {msg}")}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, e: StarletteHTTPException) -> JSONResponse:
        return JSONResponse({"error": _one_line(e.detail)}, status_code=e.status_code)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, e: Exception) -> JSONResponse:
        import logging

        logging.getLogger("cellsight.service").exception("internal error on %s", request.url.path)
        return JSONResponse({"error": f"internal error: {e.__class__.__name__}"}, status_code=500)


def _auth(app: FastAPI, token: str | None) -> None:
    if not token:
        return
    expected = f"Bearer {token}".encode()

    @app.middleware("http")
    async def bearer(request: Request, call_next: Any) -> Any:
        if request.url.path not in OPEN_PATHS and request.url.path != "/" and not request.url.path.startswith(
                "/static/"):
            got = request.headers.get("authorization", "").encode()
            if not hmac.compare_digest(got, expected):
                return JSONResponse({"error": "missing or wrong bearer token (Authorization: Bearer TOKEN)"},
                                    status_code=401, headers={"WWW-Authenticate": "Bearer"})
        return await call_next(request)


def _frame_routes(app: FastAPI, svc: VisionService, limit: int) -> None:
    def route(path: str, kind: str, summary: str) -> None:
        async def endpoint(request: Request) -> Response:
            files, capture = await _frame_request(request, limit)
            return _json(await run_in_threadpool(svc.run, kind, files, capture))

        endpoint.__name__ = f"post_{kind}"
        app.post(path, summary=summary, description=(
            "multipart/form-data with files rgb (PNG/JPEG), depth (16-bit PNG), camera (camera.json) and the cell's "
            "optional files (rack = rack.yaml, product = product.yaml, handeye = T.json); or JSON "
            '{"capture": true} for a frame from the configured camera. Returns the CLI\'s JSON plus "id".'))(endpoint)

    route("/v1/tuberack/occupancy", "occupancy", "Rack pose and slot occupancy (tuberack occupancy)")
    route("/v1/depalletize/plan", "plan", "Camshaft grasps and pick order (depalletize plan)")
    route("/v1/disassembly/predicates", "predicates", "Gaps, screws, parts as predicates (disassembly analyze)")
    route("/v1/disassembly/parts", "parts", "Drive parts in the colour image (disassembly parts)")
    route("/v1/disassembly/screws", "screws", "Screw heads (disassembly screws)")

    @app.post("/v1/tuberack/scan", summary="Active scan with the configured camera/arm, then analyze")
    async def scan(request: Request) -> Response:
        body = await _body(request, 1 << 16)
        try:
            d = json.loads(body) if body.strip() else {}
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            raise InputError("body is not valid JSON") from None
        if not isinstance(d, dict):
            raise InputError('body must be a JSON object ({"seed": N, "index": N}, both optional)')
        seed, index = d.get("seed"), d.get("index")
        for name, v in (("seed", seed), ("index", index)):
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or not 0 <= v < 2**31):
                raise InputError(f"{name} must be an integer 0..2^31-1")
        return _json(await run_in_threadpool(svc.scan, seed, index))


def _result_routes(app: FastAPI, svc: VisionService) -> None:
    @app.get("/v1/results", summary="Stored results, newest first")
    def results(cell: str | None = None, limit: int = 50) -> dict[str, Any]:
        if cell is not None and cell not in CELLS:
            raise InputError(f"cell must be one of {', '.join(CELLS)}")
        if not 1 <= limit <= 1000:
            raise InputError("limit must be 1..1000")
        return {"results": [r.to_json() for r in svc.store.list(cell, limit)]}

    @app.get("/v1/results/{result_id}", summary="One stored result (the CLI's JSON plus id, cell, kind, created)")
    def result(result_id: str) -> Response:
        return Response(svc.store.file(result_id, RESULT).read_bytes(), media_type="application/json")

    @app.get("/v1/results/{result_id}/overlay.png", summary="The result's overlay image")
    def overlay(result_id: str) -> FileResponse:
        return FileResponse(svc.overlay(result_id), media_type="image/png")

    @app.get("/v1/results/{result_id}/frame/{name}", summary="The result's input frame: rgb.png, depth.png, "
             "camera.json")
    def frame_file(result_id: str, name: str) -> FileResponse:
        if name not in FRAME_FILES:
            raise NotFound(f"no frame file {name!r} (one of {', '.join(FRAME_FILES)})")
        path = svc.store.file(result_id, name)
        return FileResponse(path, media_type="application/json" if name.endswith(".json") else "image/png")


def _type_routes(app: FastAPI, svc: VisionService) -> None:
    @app.get("/v1/types", summary="The tube-type library")
    def types() -> dict[str, Any]:
        return {"types": svc.types()}

    @app.patch("/v1/types/{type_id}", summary="Name a type")
    def rename(type_id: int, body: Rename) -> dict[str, Any]:
        return svc.rename(type_id, body.name)

    @app.post("/v1/types/merge", summary="Merge type drop into type keep")
    def merge(body: Merge) -> dict[str, Any]:
        return svc.merge(body.keep, body.drop)

    @app.get("/v1/types/{type_id}/thumbnail.png", summary="A cap crop of the type")
    def thumbnail(type_id: int) -> FileResponse:
        path = svc.thumbnail(type_id)
        if path is None:
            raise NotFound(f"type {type_id} has no thumbnail")
        return FileResponse(path, media_type="image/png")
