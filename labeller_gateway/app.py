"""The gateway's web app: the annotator page, its JSON API, and the operator's admin API.

Annotators: ``POST /api/join`` with an invite token (401 without one) gives a session; questions
are pushed on ``GET /api/events`` (server-sent events: the current question and the prefetched
next one); answers are ``POST /api/answers`` with an ``Idempotency-Key`` header and are committed
before the reply. The bus is behind ``links`` (None in tests that need no bus).
Endpoints that touch SQLite are plain ``def`` (FastAPI runs them in its thread pool), so the
event loop only streams.

Every string from outside is data: each request field is checked against its charset and length
(422 with the reason, nothing stored), the pages build their DOM from text, and every response
carries a Content-Security-Policy that lets only /static's own scripts and styles run.
"""


import asyncio
import csv
import io
import json
import re
import threading
import time
from collections.abc import AsyncIterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Callable, Literal, Protocol

from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Request, Response
from fastapi import Path as PathParam
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import MutableHeaders

from fewhug.bus import metrics
from fewhug.config import GatewayConfig
from fewhug.labeller_gateway.quality import annotator_stats
from fewhug.labeller_gateway.store import AnswerRejected, LabelStore, completion_code

STATIC = Path(__file__).parent / "static"
SESSION_COOKIE = "fewhug_session"
MTURK_PREVIEW = "ASSIGNMENT_ID_NOT_AVAILABLE"

# What each string field of a request may hold (the 422's reason names the pattern).
ANNOTATOR_ID = r"^[A-Za-z0-9_.-]{1,64}$"  # a bus key segment (it becomes a LabelAnswer's labeller_id)
_ANNOTATOR_ID = re.compile(ANNOTATOR_ID)
TOKEN = r"^[A-Za-z0-9_.-]{1,200}$"  # invite tokens (generated ones are URL-safe base64)
KEY = r"^[A-Za-z0-9_.:-]{1,100}$"  # question and lease ids, Idempotency-Key (a UUID or the like)
PARAM_NAME = r"^[A-Za-z0-9_.-]{1,64}$"
PARAM_VALUE = r"^[A-Za-z0-9 _.~:/?#\[\]@!$&()*+,;=%-]{0,200}$"  # what a URL can carry (MTurk's turkSubmitTo)
TEXT = r"^[^\x00-\x1f\x7f]{0,200}$"  # free text: one printable line (the bus spec's, for an audit target)

SECURITY_HEADERS = {
    # scripts, styles and requests from this origin only, no inline script or style, no plugins, no
    # <base> or form posts elsewhere, never framed; images also from blob: (the heatmap) and data:
    "Content-Security-Policy": "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
                               "connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
                               "frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
}


class BusLinks(Protocol):
    """What the admin API needs from the bus (``service.GatewayBus`` implements it)."""

    def versions(self) -> dict | None: ...
    def control(self, action: str, version: int | None) -> None: ...
    def weight(self, annotator_id: str, weight: float) -> None: ...
    def learning_curve(self) -> list[dict]: ...
    def heatmap_png(self) -> bytes | None: ...
    def actors(self) -> list[dict]: ...
    def actor_control(self, action: str, actor_id: str) -> None: ...
    def audit(self, action: str, operator: str, target: str, at: float) -> None: ...  # an admin action, told


class ImageSource(Protocol):
    """A question's pictures, state 'a' or 'b' with the goal (``intake.QuestionIntake``)."""

    def cached_image(self, question_id: str, which: str) -> bytes | None: ...
    def image(self, question_id: str, which: str) -> bytes | None: ...


# -- request and reply bodies (they are the OpenAPI schema the fuzz test uses) ---------------

class JoinRequest(BaseModel):
    invite: str = Field(pattern=TOKEN)
    params: dict[Annotated[str, Field(pattern=PARAM_NAME)], Annotated[str, Field(pattern=PARAM_VALUE)]] = Field(
        default_factory=dict, max_length=30)
    """The invite link's query parameters (crowd-platform ids such as PROLIFIC_PID, workerId)."""
    client_id: str | None = Field(default=None, pattern=ANNOTATOR_ID)
    """A random id the browser keeps, for annotators without a platform id."""


class JoinReply(BaseModel):
    session: str
    annotator_id: str
    preview: bool
    answered: int
    batch_size: int
    timeout_s: float
    instructions: str


class AnswerRequest(BaseModel):
    question_id: str = Field(pattern=KEY)
    lease_id: str = Field(pattern=KEY)
    answer: Literal["left", "right", "dont_know", "timeout"]
    client_latency_ms: float | None = Field(default=None, ge=0, le=86_400_000)
    """Milliseconds from showing the question to the click, measured in the browser."""


class AnswerReply(BaseModel):
    stored: bool
    answer_id: int
    late: bool
    answered: int
    replayed: bool
    batch_done: bool
    completion_code: str | None = None
    completion_url: str | None = None


class ControlRequest(BaseModel):
    action: Literal["promote", "pin", "rollback", "latest"]
    version: int | None = Field(default=None, ge=0)


class ActorControlRequest(BaseModel):
    action: Literal["pause", "resume", "estop", "clear", "reset_done"]
    actor_id: str = Field(default="*", pattern=r"^(\*|[A-Za-z0-9_.-]{1,100})$")
    """'*': every actor (reset_done needs one actor's id)."""


class WeightRequest(BaseModel):
    weight: float = Field(ge=0, le=10)
    """0 excludes the annotator's labels from selector training; 1 is normal."""


class GoldRequest(BaseModel):
    question_id: str = Field(pattern=KEY)
    closer: Literal["a", "b", "dont_know"]


class InviteRequest(BaseModel):
    note: str = Field(default="", pattern=TEXT)
    """What the invite is for (shown on the admin page and in the audit, as text)."""


# -- helpers ------------------------------------------------------------------------------

class RateLimiter:
    """Token bucket per key: ``rate`` per second, bursts of ``burst``."""

    def __init__(self, rate: float, burst: int):
        self.rate, self.burst = rate, burst
        self.buckets: dict[str, tuple[float, float]] = {}
        self.lock = threading.Lock()

    def allow(self, key: str) -> bool:
        now = time.monotonic()
        with self.lock:
            tokens, last = self.buckets.get(key, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - last) * self.rate)
            if tokens < 1.0:
                self.buckets[key] = (tokens, now)
                return False
            self.buckets[key] = (tokens - 1.0, now)
            return True


class SecurityHeaders:
    """Puts ``SECURITY_HEADERS`` on every response: pages, static files, the API, its errors and 404s
    (plain ASGI; a 500 gets them from the app's exception handler, outside every middleware)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in SECURITY_HEADERS.items():
                    headers[name] = value
            await send(message)

        await self.app(scope, receive, send_with_headers)


class RequestMetrics:
    """Counts requests by route and status and times them (plain ASGI: no per-request task)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start, status = time.perf_counter(), [500]

        async def send_and_note(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_note)
        finally:
            path = getattr(scope.get("route"), "path", "unmatched")
            metrics.GATEWAY_REQUESTS.labels(path, str(status[0])).inc()
            if not path.endswith("/events"):  # a stream's duration is not a latency
                metrics.GATEWAY_LATENCY.labels(path).observe(time.perf_counter() - start)


class Wakeups:
    """Wakes the event stream of one annotator (after an answer) or of every hungry one (new questions).

    ``notify*`` may be called from any thread; streams wait on the event loop.
    """

    def __init__(self):
        self.loop: asyncio.AbstractEventLoop | None = None
        self.events: dict[str, asyncio.Event] = {}
        self.hungry: set[str] = set()

    def event(self, annotator_id: str) -> asyncio.Event:
        self.loop = asyncio.get_running_loop()
        return self.events.setdefault(annotator_id, asyncio.Event())

    def _set(self, annotator_ids) -> None:
        for a in list(annotator_ids):
            if a in self.events:
                self.events[a].set()

    def notify(self, annotator_id: str) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._set, [annotator_id])

    def notify_hungry(self) -> None:
        if self.loop is not None and self.hungry:
            self.loop.call_soon_threadsafe(self._set, list(self.hungry))


def annotator_identity(params: dict[str, str], client_id: str | None) -> tuple[str, str, bool]:
    """(annotator id, source, preview) from an invite link's query parameters; 422 unless the id, however
    it was made, is a plain id."""
    preview = False
    if params.get("assignmentId") == MTURK_PREVIEW:
        ident, source, preview = f"mturk-preview-{client_id or 'anonymous'}", "mturk", True
    elif "PROLIFIC_PID" in params:
        ident, source = f"prolific-{params['PROLIFIC_PID']}", "prolific"
    elif "workerId" in params:
        ident, source = f"mturk-{params['workerId']}", "mturk"
    elif "annotator" in params:
        ident, source = f"user-{params['annotator']}", "invite"
    elif client_id:
        ident, source = f"anon-{client_id}", "browser"
    else:
        raise HTTPException(422, "no annotator id: give PROLIFIC_PID, workerId, annotator or client_id")
    if not _ANNOTATOR_ID.match(ident):
        raise HTTPException(422, f"annotator id {ident[:80]!r}: ids may use letters, digits, '_', '.' and '-' "
                                 "only (64 at most)")
    return ident, source, preview


def client_address(request: Request) -> str:
    """The address a request came from (rate limits and the audit go by it)."""
    return request.client.host if request.client else "unknown"


def estop_latched(actors: list[dict], last_estop: dict | None) -> dict:
    """Whether an emergency stop holds (an actor answers 'estopped'), and who sent the last one, when."""
    stopped = [a.get("actor_id") for a in actors if a.get("state") == "estopped"]
    return {"latched": bool(stopped), "actors": stopped,
            "by": last_estop["operator"] if stopped and last_estop else None,
            "at": last_estop["at"] if stopped and last_estop else None}


# -- what the routes share ----------------------------------------------------------------

@dataclass
class GatewayContext:
    """What the routes of one app share (``app.state.gateway``): the store, the questions' pictures, the bus
    links, the rate limits, the annotators' wake-ups and the hooks ``create_app`` was given."""

    cfg: GatewayConfig
    store: LabelStore
    images: ImageSource
    instructions: str
    links: BusLinks | None
    """None: no bus (the admin API's bus actions answer 503)."""
    oracle: Callable | None
    """``oracle(states, goals)``: enables the agreement stats."""
    code_secret: str
    on_answer: Callable[[], None]
    on_admin_token: Callable[[str], None]
    limiter: RateLimiter
    """Requests per annotator."""
    join_limiter: RateLimiter
    """Joins and failed sessions or admin tokens, per client address."""
    wakeups: Wakeups = field(default_factory=Wakeups)

    def session_of(self, request: Request, authorization: str | None) -> tuple[str, bool]:
        """(annotator id, preview) of the session in the Authorization header or the cookie; 401 without one."""
        token = None
        if authorization and authorization.startswith("Bearer "):
            token = authorization[7:]
        token = token or request.cookies.get(SESSION_COOKIE)
        found = self.store.session(token) if token else None
        if found is None:
            raise HTTPException(401, "no valid session: join with your invite link first",
                                headers={"WWW-Authenticate": "Bearer"})
        return found

    def slow_down_guessing(self, request: Request) -> None:
        """A wrong session or admin token counts against its address, so guessing is slow: 429 past the burst."""
        if not self.join_limiter.allow(client_address(request)):
            raise HTTPException(429, "too many failed attempts; slow down", headers={"Retry-After": "1"})

    def record(self, action: str, who: str, target: str = "") -> None:
        """Keep an admin action in the audit table and tell the bus, after it was taken."""
        entry = self.store.add_audit(action, who, target, published=self.links is not None)
        if self.links is not None:
            self.links.audit(action, who, target, entry["at"])

    def need_links(self) -> BusLinks:
        if self.links is None:
            raise HTTPException(503, "the gateway is not connected to a bus")
        return self.links


async def gateway(request: Request) -> GatewayContext:  # async: no thread-pool hop for an attribute
    return request.app.state.gateway


Gateway = Annotated[GatewayContext, Depends(gateway)]


# async: after the first request a session is a dict lookup, not worth a thread-pool hop
async def annotator(request: Request, gw: Gateway,
                    authorization: Annotated[str | None, Header()] = None) -> tuple[str, bool]:
    try:
        annotator_id, preview = gw.session_of(request, authorization)
    except HTTPException:
        gw.slow_down_guessing(request)
        raise
    if not gw.limiter.allow(annotator_id):
        raise HTTPException(429, "too many requests; slow down", headers={"Retry-After": "1"})
    return annotator_id, preview


async def answering_annotator(who: Annotated[tuple, Depends(annotator)]) -> str:
    annotator_id, preview = who
    if preview:
        raise HTTPException(403, "preview mode: accept the task before answering")
    return annotator_id


def admin(request: Request, gw: Gateway, authorization: Annotated[str | None, Header()] = None) -> str:
    """Who is asking (``admin@<client address>``, for the audit), if the header holds the admin token.
    Plain def: the hash is read from the database, off the event loop."""
    token = authorization[7:] if authorization and authorization.startswith("Bearer ") else ""
    if not token or not gw.store.is_admin_token(token):
        gw.slow_down_guessing(request)
        raise HTTPException(401, "admin token required (Authorization: Bearer ...)",
                            headers={"WWW-Authenticate": "Bearer"})
    return f"admin@{client_address(request)}"


# -- pages ----------------------------------------------------------------------------------
pages = APIRouter()


@pages.get("/", include_in_schema=False)
def page() -> FileResponse:
    return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


@pages.get("/admin", include_in_schema=False)
def admin_page() -> FileResponse:
    return FileResponse(STATIC / "admin.html", headers={"Cache-Control": "no-cache"})


# -- the labelling API (annotators) -----------------------------------------------------------
labelling_api = APIRouter()


@labelling_api.post("/api/join", responses={401: {"description": "invalid invite"}})
def join(body: JoinRequest, request: Request, response: Response, gw: Gateway) -> JoinReply:
    if not gw.join_limiter.allow(client_address(request)):
        raise HTTPException(429, "too many join attempts; slow down", headers={"Retry-After": "1"})
    if not gw.store.valid_invite(body.invite):
        raise HTTPException(401, "this invite link is not valid")
    annotator_id, source, preview = annotator_identity(body.params, body.client_id)
    session = gw.store.join(annotator_id, source, body.params, body.invite, preview)
    response.set_cookie(SESSION_COOKIE, session, httponly=True, samesite="strict")
    return JoinReply(session=session, annotator_id=annotator_id, preview=preview,
                     answered=gw.store.answered_count(annotator_id), batch_size=gw.cfg.batch_size,
                     timeout_s=gw.cfg.question_timeout_s, instructions=gw.instructions)


@labelling_api.get("/api/events", response_class=EventSourceResponse,
                   responses={401: {"description": "no session"}, 403: {"description": "preview"}})
async def events(request: Request, annotator_id: Annotated[str, Depends(answering_annotator)], gw: Gateway
                 ) -> AsyncIterable[ServerSentEvent]:
    window = 1 + gw.cfg.prefetch  # the current question and the prefetched ones
    wake = gw.wakeups.event(annotator_id)
    sent: list[str] | None = None
    n = 0
    while not await request.is_disconnected():
        wake.clear()
        leases = await run_in_threadpool(gw.store.active_leases, annotator_id, window)
        (gw.wakeups.hungry.add if len(leases) < window else gw.wakeups.hungry.discard)(annotator_id)
        ids = [lease.id for lease in leases]
        if ids != sent:  # whenever they change
            sent, n = ids, n + 1
            yield ServerSentEvent(event="questions", id=str(n), data={
                "leases": [lease.payload(gw.cfg.question_timeout_s) for lease in leases]})
        try:  # an answer or a new question wakes us; the timeout also catches expired leases
            await asyncio.wait_for(wake.wait(), timeout=2.0)
        except TimeoutError:
            pass
    gw.wakeups.hungry.discard(annotator_id)


@labelling_api.get("/api/questions/{question_id}/{which}.jpg", response_class=Response,
                   responses={200: {"content": {"image/jpeg": {}}}, 404: {"description": "unknown question"}})
async def image(question_id: Annotated[str, PathParam(pattern=KEY)], which: Literal["a", "b"],
                who: Annotated[tuple, Depends(annotator)], gw: Gateway) -> Response:
    data = gw.images.cached_image(question_id, which)  # a dict lookup: fine on the event loop
    if data is None:  # not in memory (after a restart): read the states and draw, off the event loop
        data = await run_in_threadpool(gw.images.image, question_id, which)
    if data is None:
        raise HTTPException(404, f"unknown question {question_id!r}")
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=86400, immutable"})


@labelling_api.post("/api/answers", responses={
    401: {"description": "no session"}, 403: {"description": "preview or someone else's lease"},
    404: {"description": "unknown question or lease"}, 409: {"description": "already answered"},
    410: {"description": "lease expired"}, 413: {"description": "body too large"},
    422: {"description": "invalid body, or key reused with another body"}, 429: {"description": "rate limit"}})
def answer(body: AnswerRequest, annotator_id: Annotated[str, Depends(answering_annotator)],
           idempotency_key: Annotated[str, Header(pattern=KEY)], gw: Gateway) -> AnswerReply:
    try:
        result, replayed = gw.store.answer(annotator_id, idempotency_key, body.question_id, body.lease_id,
                                           body.answer, body.client_latency_ms)
    except AnswerRejected as e:
        metrics.GATEWAY_REJECTED.labels(str(e.status)).inc()
        raise HTTPException(e.status, e.reason) from None
    if not replayed:
        metrics.GATEWAY_ANSWERS.labels(body.answer).inc()
        if result["late"]:
            metrics.GATEWAY_LATE.inc()
        gw.on_answer()
    gw.wakeups.notify(annotator_id)
    batch_size, url = gw.cfg.batch_size, gw.cfg.completion_url
    done = body.answer != "timeout" and result["answered"] % batch_size == 0
    code = completion_code(gw.code_secret, annotator_id, result["answered"] // batch_size) if done else None
    return AnswerReply(**result, replayed=replayed, batch_done=done, completion_code=code,
                       completion_url=url.format(code=code) if code and url else None)


# -- the admin API (operators) ----------------------------------------------------------------
admin_api = APIRouter()
Admin = Annotated[str, Depends(admin)]


@admin_api.get("/admin/api/overview", dependencies=[Depends(admin)])
def overview(gw: Gateway) -> dict:
    store, links = gw.store, gw.links
    counts = store.counts()
    stats = annotator_stats(store.rows(), gw.oracle)
    actors = links.actors() if links else []
    return {"counts": counts, "annotators": stats, "invites": store.invite_rows(),
            "selector": links.versions() if links else None, "actors": actors,
            "learning_curve": links.learning_curve() if links else [],
            "audit": store.audit(50), "estop": estop_latched(actors, store.last_audit("estop"))}


@admin_api.get("/admin/api/heatmap.png", dependencies=[Depends(admin)], response_class=Response,
               responses={200: {"content": {"image/png": {}}}, 404: {"description": "no heatmap for this env yet"}})
def heatmap(gw: Gateway) -> Response:
    png = gw.need_links().heatmap_png()
    if png is None:
        raise HTTPException(404, "no heatmap: not a 2-D env, or no selector version yet")
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})


@admin_api.post("/admin/api/selector")
def selector_control(body: ControlRequest, who: Admin, gw: Gateway) -> dict:
    bus = gw.need_links()
    if body.action in ("promote", "pin") and body.version is None:
        raise HTTPException(422, f"{body.action} needs a version")
    bus.control(body.action, body.version)
    gw.record(body.action, who, "" if body.version is None else f"v{body.version}")  # as the operator CLI's
    return {"sent": body.action, "version": body.version}


@admin_api.post("/admin/api/actors")
def actor_control(body: ActorControlRequest, who: Admin, gw: Gateway) -> dict:
    bus = gw.need_links()
    if body.action == "reset_done" and body.actor_id == "*":
        raise HTTPException(422, "reset_done needs the actor_id of the robot that was reset")
    bus.actor_control(body.action, body.actor_id)
    gw.record(body.action, who, body.actor_id)
    return {"sent": body.action, "actor_id": body.actor_id}


@admin_api.post("/admin/api/annotators/{annotator_id}/weight")
def set_weight(annotator_id: Annotated[str, PathParam(pattern=ANNOTATOR_ID)], body: WeightRequest, who: Admin,
               gw: Gateway) -> dict:
    if not gw.store.set_weight(annotator_id, body.weight):
        raise HTTPException(404, f"unknown annotator {annotator_id!r}")
    if gw.links is not None:
        gw.links.weight(annotator_id, body.weight)
    gw.record("weight", who, f"{annotator_id}={body.weight:g}")
    return {"annotator_id": annotator_id, "weight": body.weight}


@admin_api.post("/admin/api/gold")
def set_gold(body: GoldRequest, who: Admin, gw: Gateway) -> dict:
    if not gw.store.set_gold(body.question_id, body.closer):
        raise HTTPException(404, f"unknown question {body.question_id!r}")
    gw.record("gold", who, f"{body.question_id}={body.closer}")
    return {"question_id": body.question_id, "gold": body.closer}


@admin_api.post("/admin/api/invites")
def new_invite(body: InviteRequest, request: Request, who: Admin, gw: Gateway) -> dict:
    token = gw.store.add_invite(note=body.note)
    gw.record("invite", who, body.note)  # the note, not the token: the audit travels on the bus
    return {"invite": token, "url": f"{str(request.base_url).rstrip('/')}/?invite={token}"}


@admin_api.post("/admin/api/admin-token")
def rotate_admin_token(request: Request, who: Admin, gw: Gateway) -> dict:
    """A new admin token; the one this request came with stops working now."""
    token = gw.store.rotate_admin_token()
    gw.on_admin_token(token)
    gw.record("rotate_admin_token", who)
    return {"admin_url": f"{str(request.base_url).rstrip('/')}/admin#token={token}"}


@admin_api.get("/admin/api/export.{fmt}", dependencies=[Depends(admin)], response_class=Response)
def export(fmt: Literal["csv", "jsonl"], gw: Gateway) -> Response:
    rows = gw.store.rows()
    if fmt == "jsonl":
        text = "".join(json.dumps(r) + "\n" for r in rows)
        return Response(text, media_type="application/x-ndjson",
                        headers={"Content-Disposition": "attachment; filename=answers.jsonl"})
    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: json.dumps(v) if isinstance(v, list) else v for k, v in r.items()})
    return Response(buf.getvalue(), media_type="text/csv",
                    headers={"Content-Disposition": "attachment; filename=answers.csv"})


# -- the app ------------------------------------------------------------------------------------

def server_error(request: Request, exc: Exception) -> JSONResponse:  # (the error is still raised and logged)
    return JSONResponse({"detail": "internal error"}, status_code=500, headers=SECURITY_HEADERS)


def rejected(request: Request, exc: AnswerRejected) -> JSONResponse:
    return JSONResponse({"detail": exc.reason}, status_code=exc.status)


def create_app(cfg: GatewayConfig, store: LabelStore, images: "ImageSource", admin_token: str | None,
               instructions: str, links: BusLinks | None = None, oracle=None, code_secret: str = "",
               on_answer: Callable[[], None] = lambda: None,
               on_admin_token: Callable[[str], None] = lambda token: None) -> FastAPI:
    """The FastAPI app over one store. ``images`` draws the questions' JPEGs (a ``QuestionIntake``);
    ``admin_token``: the token to accept from now on (None: the one whose hash the store holds);
    ``oracle(states, goals)`` enables agreement stats; ``on_answer`` is called after each newly
    committed answer (it wakes the outbox); ``on_admin_token(token)`` after the admin page made a new
    token (it rewrites OUT/gateway.json)."""
    if admin_token is not None:
        store.set_admin_token(admin_token)
    app = FastAPI(title="FewHug label gateway", version="1", max_body_size=cfg.max_body_bytes)
    if cfg.cors_origins:  # closed unless the operator names the origins
        app.add_middleware(CORSMiddleware, allow_origins=list(cfg.cors_origins), allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type", "Idempotency-Key"])
    # Joins are limited per client address; a classroom behind one NAT shares it, hence 10x.
    gw = GatewayContext(cfg, store, images, instructions, links, oracle, code_secret, on_answer, on_admin_token,
                        limiter=RateLimiter(cfg.rate_per_s, cfg.rate_burst),
                        join_limiter=RateLimiter(10 * cfg.rate_per_s, 10 * cfg.rate_burst))
    app.state.gateway, app.state.wakeups, app.state.store = gw, gw.wakeups, store
    app.add_middleware(RequestMetrics)
    app.add_middleware(SecurityHeaders)  # the last added is the outermost: CORS answers get them too
    app.exception_handler(Exception)(server_error)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    for router in (pages, labelling_api, admin_api):
        app.include_router(router)
    app.exception_handler(AnswerRejected)(rejected)
    return app
