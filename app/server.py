"""The clinic server: ``create_app(settings)`` and ``serve`` (``hipexo serve``).

On start it applies the database migrations, marks any trial left ``running`` by a
previous, interrupted server as ``aborted`` (recovering its recording), and starts the
supervisor. Every route except ``GET /api/health`` needs the bearer token. Domain errors
become 404 / 409 / 422 with a message naming what is wrong; a bad request never gets a
500.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from typing import Any
from urllib.parse import quote

from fastapi import FastAPI, Request, status
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from sqlalchemy.engine import Engine
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from app.api.deps import AppState
from app.api.routes import sessions, subjects, system, trials
from app.api.schemas import ValidationProblem
from app.clinic import Clinic, RuntimeUnavailable
from app.clinic.outcomes import DatabaseUnavailable, OutcomeStore, describe_db_error
from app.clinic.recordings import RecordingStore
from app.clinic.service import InsufficientStorage
from app.clinic.visits import Visits
from app.db import crud
from app.db.actor import Actor, acting, client_address
from app.db.engine import make_engine, make_session_factory
from app.db.health import check_database
from app.db.migrate import upgrade
from app.settings import TOKEN_FILE, Settings, torque_reference
from app.supervisor import Supervisor, TrialResult
from controller.core.tasks import TASK_NAMES

log = logging.getLogger(__name__)


def _store_outcome(outcomes: OutcomeStore, outcome: TrialResult) -> None:
    """A finished trial: its sidecar beside the recording first, then the database."""
    outcomes.store_result(
        trial_id=outcome.trial_id,
        state=outcome.state,
        fault=outcome.fault,
        summary=outcome.summary,
        snapshots=outcome.snapshots,
        bins=outcome.bins,
    )


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):  # NaN, inf: not JSON
        return None
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def create_app(settings: Settings) -> FastAPI:
    """The clinic app; :class:`~app.db.health.DatabaseRefused` if the database is damaged,
    unreachable or lost (nothing has been written then)."""
    note = check_database(
        settings.database_url, settings.recordings_dir, new_database=settings.new_database
    )
    if note:
        log.warning("%s", note)
        print(f"hipexo serve: {note}", flush=True)
    upgrade(settings.database_url)
    engine = make_engine(settings.database_url)
    factory = make_session_factory(engine)
    store = RecordingStore(settings.recordings_dir)
    outcomes = OutcomeStore(factory, store)
    # Recovery first: nothing may run before the last server's trials are closed; an
    # outcome a previous server could not store is applied from its sidecar.
    Visits(factory, store, lambda: None, settings.exports_dir).recover_interrupted(outcomes)
    store.keep_reserve(settings.config.storage)
    supervisor = Supervisor(
        settings.config,
        settings.recordings_dir,
        on_finished=lambda outcome: _store_outcome(outcomes, outcome),
    )
    clinic = Clinic(
        factory,
        supervisor,
        store,
        settings.exports_dir,
        reference=torque_reference(settings),
        outcomes=outcomes,
    )
    app = FastAPI(
        title="hipexo",
        version="0.1.0",
        lifespan=_lifespan(supervisor, outcomes, engine),
        description="Clinic API of hipexo: subjects, sessions, trials, recordings.",
        responses={422: {"model": ValidationProblem, "description": "invalid request"}},
    )
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    app.add_middleware(ApiActor)
    app.state.hipexo = AppState(settings, factory, supervisor, clinic)
    _add_routes(app, settings)
    _add_exception_handlers(app)
    return app


def _lifespan(
    supervisor: Supervisor, outcomes: OutcomeStore, engine: Engine
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """What the app runs at its end: the runtime shut down, outcomes and database closed."""

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        yield
        supervisor.shutdown()
        outcomes.close()
        engine.dispose()

    return lifespan


def _add_routes(app: FastAPI, settings: Settings) -> None:
    trials_router = trials.make_router(settings.config.clinic)
    for router in (system.public, system.router, subjects.router, sessions.router, trials_router):
        app.include_router(router)


def _add_exception_handlers(app: FastAPI) -> None:
    """Every expected failure answers with its status and a sentence, never a 500."""

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == status.HTTP_400_BAD_REQUEST:
            # A body FastAPI cannot even parse (bad bytes, bad JSON) is an invalid request.
            return JSONResponse(
                {"detail": "the request body is not valid JSON", "errors": []},
                status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
            )
        if exc.status_code == status.HTTP_405_METHOD_NOT_ALLOWED:
            # Starlette names only the first route matching the path; name every method.
            exc.headers = {**(exc.headers or {}), "Allow": _allowed_methods(app, request)}
        return await http_exception_handler(request, exc)

    @app.exception_handler(crud.NotFound)
    async def not_found(_r: Request, exc: crud.NotFound) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(crud.Conflict)
    async def conflict(_r: Request, exc: crud.Conflict) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(crud.InvalidInput)
    async def invalid(_r: Request, exc: crud.InvalidInput) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(RuntimeUnavailable)
    async def unavailable(_r: Request, exc: RuntimeUnavailable) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.exception_handler(InsufficientStorage)
    async def no_space(_r: Request, exc: InsufficientStorage) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=507)

    @app.exception_handler(DatabaseUnavailable)
    async def db_unavailable(_r: Request, exc: DatabaseUnavailable) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.exception_handler(OperationalError)
    async def db_error(_r: Request, exc: OperationalError) -> JSONResponse:
        # Locked by another writer, disk full, server gone: a sentence, never a 500.
        log.error("database error: %s", describe_db_error(exc))
        return JSONResponse(
            {
                "detail": f"the database cannot be written now ({describe_db_error(exc)}); "
                "nothing was changed: try again in a moment"
            },
            status_code=503,
        )

    @app.exception_handler(RequestValidationError)
    async def validation(_r: Request, exc: RequestValidationError) -> JSONResponse:
        problems = []
        for err in exc.errors():
            loc = [str(p) for p in err.get("loc", ())]
            if len(loc) > 1 and loc[0] == "body" and loc[1] in TASK_NAMES:
                del loc[1]  # the per-task body model's tag: the task is in the message
            where = ".".join(p for p in loc if p != "body")
            msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
            problems.append(f"{where}: {msg}" if where else msg)
        return JSONResponse(
            {"detail": "; ".join(problems), "errors": _jsonable(exc.errors())}, status_code=422
        )


def _allowed_methods(app: FastAPI, request: Request) -> str:
    """Every method the app serves at the request's path, for a 405's Allow header."""
    methods: set[str] = set()
    for route in app.routes:
        if isinstance(route, APIRoute):
            match, _ = route.matches({**request.scope, "method": ""})
            if match is not Match.NONE:
                methods |= route.methods or set()
    return ", ".join(sorted(methods))


class ApiActor:
    """ASGI middleware: every action a request causes is audited as the API's, with the
    client's address (:mod:`app.db.actor`; route handlers run in threads that copy it)."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        with acting(Actor("api", client_address(scope.get("client")))):
            await self.app(scope, receive, send)


class BodyLimit:
    """ASGI middleware: refuse request bodies over ``limit`` bytes with 413.

    Checks the Content-Length header up front and counts the bytes of bodies sent
    without one (chunked), so no body of any size is read past the limit.
    """

    def __init__(self, app: Any, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        too_big = JSONResponse(
            {"detail": f"request body too large (limit {self.limit} bytes)"},
            status_code=status.HTTP_413_CONTENT_TOO_LARGE,
        )
        if length is not None and (not length.isdigit() or int(length) > self.limit):
            await too_big(scope, receive, send)
            return
        seen = 0
        over = False
        replaced = False

        async def counted_receive() -> Any:
            nonlocal seen, over
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    over = True
                    raise _TooLarge
            return message

        async def guarded_send(message: Any) -> None:
            # Whatever the app answers to a body cut off at the limit becomes the 413.
            nonlocal replaced
            if over:
                if not replaced and message["type"] == "http.response.start":
                    replaced = True
                    await too_big(scope, receive, send)
                return
            await send(message)

        try:
            await self.app(scope, counted_receive, guarded_send)
        except _TooLarge:
            if not replaced:
                await too_big(scope, receive, send)


class _TooLarge(Exception):
    pass


def device_description(settings: Settings) -> str:
    """The configured device in words, for the start line."""
    cfg = settings.config
    if cfg.device != "can":
        return "simulated exoskeleton"
    can = cfg.can
    where = ", ".join(f"{k} {v}" for k, v in can.options.items() if k in ("host", "port"))
    return f"CAN exoskeleton: {can.interface} channel {can.channel}" + (
        f" ({where})" if where else ""
    )


class PortDispatch:
    """One ASGI app for the server's two ports: the API's, and the dashboard's gate.

    Both are served by one uvicorn (one event loop, one shutdown), told apart by the
    port a request came in on; the API app also gets the lifespan events."""

    def __init__(self, api: Any, dashboard: Any, dashboard_port: int) -> None:
        self.api, self.dashboard, self.dashboard_port = api, dashboard, dashboard_port

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        server = scope.get("server")
        if scope["type"] != "lifespan" and server and int(server[1]) == self.dashboard_port:
            await self.dashboard(scope, receive, send)
        else:
            await self.api(scope, receive, send)


def _exit_cleanly_on_sigterm() -> None:
    """SIGTERM unlinks the runtime's semaphores before it ends the process.

    uvicorn catches SIGTERM while it serves and, once it has shut down (the runtime's
    processes stopped), raises it again under the handler that was there before. Under
    the default handler that kills the process before any ``atexit`` hook, so
    multiprocessing never unlinked the semaphores of the runtime's queues and its
    resource tracker warned of them ("leaked semaphore objects") at every stop. The
    handler runs the finalizers multiprocessing would run at exit (priority >= 0: the
    semaphores, the queues' pipes), then lets the signal end the process as before: a
    full interpreter exit joined every thread and child again and took over 10 s when a
    stop came while the runtime was still loading."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _finalize_and_end)


def _finalize_and_end(signum: int, _frame: object) -> None:
    from multiprocessing import util

    util._run_finalizers(0)  # type: ignore[attr-defined]  # multiprocessing's own exit step
    signal.signal(signum, signal.SIG_DFL)
    signal.raise_signal(signum)


def serve(settings: Settings) -> None:
    import uvicorn

    from app.access import HostGuard, PortBusy, listen_socket, redact_server_logs
    from web.dashboard.gate import WS_MAX_BYTES, Gate, local_names
    from web.dashboard.page import profiles_for, start_dashboard

    # Both ports first (SO_REUSEADDR, as uvicorn binds): a port in use is named before
    # anything starts, and TIME_WAIT connections of a stopped server do not block a restart.
    try:
        sockets = [
            listen_socket(settings.host, settings.api_port, "--api-port"),
            listen_socket(settings.host, settings.dashboard_port, "--dashboard-port"),
        ]
    except PortBusy as exc:
        raise SystemExit(f"hipexo serve: {exc}") from None
    app = create_app(settings)
    state: AppState = app.state.hipexo
    try:
        dashboard = start_dashboard(
            settings, state.clinic, state.supervisor, profiles_for(settings)
        )
    except BaseException:
        state.supervisor.shutdown()
        raise
    names = local_names(settings.host)
    token_file = settings.data_dir / TOKEN_FILE
    gate = Gate(
        port=settings.dashboard_port,
        internal_port=dashboard.internal_port,
        token=settings.token,
        secret=dashboard.secret,
        token_hint="in HIPEXO_TOKEN" if os.environ.get("HIPEXO_TOKEN") else f"in {token_file}",
        names=names,
    )
    config = uvicorn.Config(
        HostGuard(PortDispatch(app, gate, settings.dashboard_port), names),
        log_level="info",
        ws_max_size=WS_MAX_BYTES,
        ws_per_message_deflate=False,  # the loop shares the cores; viser sends uncompressed
        proxy_headers=False,  # X-Forwarded-For from any local program would forge the client
    )
    redact_server_logs()
    print(f"hipexo clinic server ({device_description(settings)}), data in {settings.data_dir}")
    print(f"  API:       http://{settings.host}:{settings.api_port}/api  (docs: /docs)")
    print(f"  dashboard: {dashboard.url}/?token={quote(settings.token, safe='')}")
    print(
        "  log in with the token in HIPEXO_TOKEN or in "
        f"{token_file}: 'Authorization: Bearer <token>'",
        flush=True,
    )
    _exit_cleanly_on_sigterm()
    try:
        uvicorn.Server(config).run(sockets=sockets)
    finally:
        dashboard.stop()
        for sock in sockets:
            sock.close()
