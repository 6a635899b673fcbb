"""The local study server (``evalkit study serve``): the HIT pages and the run's videos on this
machine for an in-lab study, pseudonymous participants, answers in SQLite (WAL, one transaction per
submission, a resubmission stored once), exported in the results format.

The HTTP side is Starlette on uvicorn (asyncio, h11): one event loop holds every connection, the
database work runs on a bounded thread pool, and the limits a lab can rely on are set here:

- at most ``max_connections`` open connections (default 1000: a participant's browser opens up to six
  while videos load, and an idle one is closed after :data:`KEEP_ALIVE` seconds); while more are open,
  every request gets a clean ``503 Service Unavailable`` with ``Connection: close`` and nothing
  stored, and the HIT page sends its answers again until they are taken;
- a request head must arrive within :data:`HEAD_TIMEOUT` seconds and its body within
  :data:`BODY_TIMEOUT` (else ``408`` and the connection closed); an idle keep-alive connection is
  closed after :data:`KEEP_ALIVE` seconds;
- a body over :data:`MAX_BODY` bytes gets ``413`` and the connection closed, unread;
- an assignment belongs to the participant it was given to (their cookie) and carries a random token
  in its page's form: a submission without both is refused with ``403`` and stores nothing; a
  ``POST`` whose ``Origin`` is another site is refused too;
- open assignments count toward ``[study] workers`` per HIT, and one not submitted within
  ``[study] assignment_timeout`` is released (its slot goes to the next participant).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import re
import secrets
import socket
import sqlite3
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

from evalkit.errors import EvalkitError
from evalkit.run import RunFolder
from study.config import StudyConfig
from study.design import Comparison, read_manifest
from study.pages import Media, environment, render_hit
from study.results import LOCAL_MARK, write_batch_csv
from study.trial import COMPARISON

SCHEMA_VERSION = 2
SCHEMA = ("""
CREATE TABLE IF NOT EXISTS participants (
    participant_id TEXT PRIMARY KEY,
    created TEXT NOT NULL
)""", """
CREATE TABLE IF NOT EXISTS assignments (
    assignment_id TEXT PRIMARY KEY,
    hit_id TEXT NOT NULL,
    participant_id TEXT NOT NULL REFERENCES participants(participant_id),
    accept_time TEXT NOT NULL,
    submit_time TEXT,
    responses TEXT,
    status TEXT NOT NULL CHECK (status IN ('open', 'Submitted', 'released')),
    token TEXT NOT NULL,
    released_time TEXT,
    UNIQUE (hit_id, participant_id)
)""", "CREATE INDEX IF NOT EXISTS assignments_status ON assignments (status, hit_id)")
MEDIA_TYPES = {".mp4": "video/mp4", ".webm": "video/webm", ".png": "image/png", ".gif": "image/gif",
               ".webp": "image/webp", ".jpg": "image/jpeg"}  # fmt: skip
COOKIE = "evalkit_participant"
MAX_BODY = 1 << 20  # bytes of a submission; 30 answers take about 2 KB
MAX_CONNECTIONS = 1000  # open connections served at once (a browser opens up to 6 for videos); more get 503
MAX_HEAD = 64 * 1024  # bytes of a request line and headers; more get 400 from the HTTP layer
MAX_PATH = 1024  # characters of a media path (names in renders/ are far shorter); longer is 404
HEAD_TIMEOUT = 10.0  # seconds for a request line and headers to arrive
BODY_TIMEOUT = 30.0  # seconds for a body to arrive
KEEP_ALIVE = 5  # seconds an idle connection is kept
THREADS = 16  # threads for the database and page work
TOKEN_MARK = "evalkit-assignment-token-here"  # in a cached page, replaced by the assignment's token
_PARTICIPANT = re.compile(r"P-[0-9a-f]{16}")
_ASSIGNMENT = re.compile(r"L[0-9a-f]{20}")


def _iso(dt: datetime) -> str:
    return dt.astimezone(UTC).isoformat(timespec="seconds")


def _utcnow() -> datetime:
    return datetime.now(UTC)


@dataclass(frozen=True)
class Ticket:
    """An open assignment as its participant sees it: the HIT, the id and the form's token."""

    assignment_id: str
    hit_id: str
    token: str


class StudyDB:
    """The answers of a local study in SQLite (WAL mode). ``clock`` gives the current time (aware)."""

    def __init__(self, path: Path, *, timeout: float = 3600, clock: Callable[[], datetime] = _utcnow):
        self.path = Path(path)
        self.timeout = timedelta(seconds=timeout)
        self.clock = clock
        self._write_lock = threading.Lock()
        self._local = threading.local()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            with contextlib.closing(self.connect()) as con:
                con.execute("PRAGMA journal_mode=WAL")
                self._migrate(con)
                for statement in SCHEMA:
                    con.execute(statement)
                con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except sqlite3.DatabaseError as exc:
            raise EvalkitError(f"{self.path}: not a study database ({exc})") from None

    def _migrate(self, con: sqlite3.Connection) -> None:
        """Databases of the first schema (no tokens, no released state): copied into the new table,
        each open assignment given a token (its participant gets it with their next page)."""
        cols = [r[1] for r in con.execute("PRAGMA table_info(assignments)")]
        if not cols or "token" in cols:
            return
        con.execute("BEGIN IMMEDIATE")
        try:
            con.execute("ALTER TABLE assignments RENAME TO assignments_v1")
            con.execute(SCHEMA[1])
            rows = con.execute("SELECT assignment_id, hit_id, participant_id, accept_time, submit_time, responses, "
                               "status FROM assignments_v1").fetchall()  # fmt: skip
            for row in rows:
                con.execute("INSERT INTO assignments VALUES (?, ?, ?, ?, ?, ?, ?, ?, NULL)",
                            (*row, secrets.token_hex(16)))  # fmt: skip
            con.execute("DROP TABLE assignments_v1")
        except BaseException:
            con.execute("ROLLBACK")
            raise
        con.execute("COMMIT")

    def connect(self) -> sqlite3.Connection:
        con = sqlite3.connect(self.path, timeout=60, isolation_level=None)  # transactions are explicit
        con.execute("PRAGMA foreign_keys=ON")
        return con

    @contextlib.contextmanager
    def _connection(self):
        """This thread's connection to the database, kept open between calls."""
        con = getattr(self._local, "con", None)
        if con is None:
            con = self._local.con = self.connect()
        yield con

    @contextlib.contextmanager
    def transaction(self, *, durable: bool = True):
        """One write transaction. The threads of this process take turns on a lock (SQLite's own
        busy wait sleeps in steps of up to 100 ms, which under a crowd costs more than the writes);
        another process (``study export``) still waits on SQLite's lock. ``durable=False`` skips the
        sync to disk at commit: for records a crash may lose harmlessly (a participant id, an
        assignment not yet answered), never for answers."""
        with self._write_lock, self._connection() as con:
            con.execute(f"PRAGMA synchronous={'FULL' if durable else 'NORMAL'}")
            con.execute("BEGIN IMMEDIATE")  # one writer at a time: the HIT choice and the insert agree
            try:
                yield con
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise

    def _release_expired(self, con: sqlite3.Connection) -> None:
        now = self.clock()
        con.execute("UPDATE assignments SET status = 'released', released_time = ? "
                    "WHERE status = 'open' AND accept_time < ?", (_iso(now), _iso(now - self.timeout)))  # fmt: skip

    def new_participant(self) -> str:
        pid = f"P-{secrets.token_hex(8)}"
        with self.transaction(durable=False) as con:
            con.execute("INSERT INTO participants VALUES (?, ?)", (pid, _iso(self.clock())))
        return pid

    def has_participant(self, pid: str) -> bool:
        with self._connection() as con:
            return con.execute("SELECT 1 FROM participants WHERE participant_id = ?", (pid,)).fetchone() is not None

    def assign(self, pid: str, hit_ids: list[str], workers: int) -> Ticket | None:
        """The participant's open assignment, or a new one on the HIT with the fewest answers among
        those they have not taken; ``None`` when every HIT has its ``workers`` assignments submitted
        or open (open ones hold their slot until submitted or released) or they did them all."""
        with self.transaction(durable=False) as con:
            self._release_expired(con)
            row = con.execute("SELECT assignment_id, hit_id, token FROM assignments "
                              "WHERE participant_id = ? AND status = 'open'", (pid,)).fetchone()  # fmt: skip
            if row:
                return Ticket(*row)
            taken = {r[0] for r in con.execute("SELECT hit_id FROM assignments WHERE participant_id = ?", (pid,))}
            load = dict(con.execute("SELECT hit_id, COUNT(*) FROM assignments WHERE status != 'released' "
                                    "GROUP BY hit_id").fetchall())  # fmt: skip
            options = [h for h in hit_ids if h not in taken and load.get(h, 0) < workers]
            if not options:
                return None
            order = {h: i for i, h in enumerate(hit_ids)}
            hit = min(options, key=lambda h: (load.get(h, 0), order[h]))
            ticket = Ticket(f"L{secrets.token_hex(10)}", hit, secrets.token_hex(16))
            con.execute("INSERT INTO assignments VALUES (?, ?, ?, ?, NULL, NULL, 'open', ?, NULL)",
                        (ticket.assignment_id, hit, pid, _iso(self.clock()), ticket.token))  # fmt: skip
            return ticket

    def assignment(self, aid: str) -> dict[str, Any] | None:
        with self._connection() as con:
            cur = con.execute("SELECT * FROM assignments WHERE assignment_id = ?", (aid,))
            row = cur.fetchone()
            return dict(zip([d[0] for d in cur.description], row, strict=True)) if row else None

    def submit(self, aid: str, pid: str | None, token: str, responses: str, workers: int) -> str:
        """Store the answers of an assignment for its participant, in one transaction. Returns
        ``"stored"``; ``"already"`` when it was submitted before (the first submission stands);
        ``"unknown"`` (no such assignment); ``"foreign"`` (another participant's, or the wrong token:
        nothing stored); ``"expired"`` (released, and its HIT has since filled up)."""
        with self.transaction() as con:
            self._release_expired(con)
            row = con.execute("SELECT status, participant_id, token, hit_id FROM assignments "
                              "WHERE assignment_id = ?", (aid,)).fetchone()  # fmt: skip
            if row is None:
                return "unknown"
            status, owner, want, hit = row
            if pid != owner or not hmac.compare_digest(token.encode(), want.encode()):
                return "foreign"
            if status == "Submitted":
                return "already"
            if status == "released":  # a late submission keeps its answers while the HIT has room
                used = con.execute("SELECT COUNT(*) FROM assignments WHERE hit_id = ? AND status != 'released'",
                                   (hit,)).fetchone()[0]  # fmt: skip
                if used >= workers:
                    return "expired"
            con.execute("UPDATE assignments SET responses = ?, submit_time = ?, status = 'Submitted', "
                        "released_time = NULL WHERE assignment_id = ?",
                        (responses, _iso(self.clock()), aid))  # fmt: skip
            return "stored"

    def submitted(self) -> list[dict[str, Any]]:
        with contextlib.closing(self.connect()) as con:
            con.row_factory = sqlite3.Row
            return [dict(r) for r in con.execute("SELECT * FROM assignments WHERE status = 'Submitted' "
                                                 "ORDER BY submit_time, assignment_id")]  # fmt: skip

    def counts(self) -> dict[str, int]:
        """Participants and assignments open, submitted and released (expired ones released first)."""
        with self.transaction(durable=False) as con:
            self._release_expired(con)
            p = con.execute("SELECT COUNT(*) FROM participants").fetchone()[0]
            by = dict(con.execute("SELECT status, COUNT(*) FROM assignments GROUP BY status").fetchall())
        return {"participants": p, "open": by.get("open", 0), "submitted": by.get("Submitted", 0),
                "released": by.get("released", 0)}  # fmt: skip


def db_path(run: RunFolder) -> Path:
    return run.study_dir / "local.sqlite"


def export(run: RunFolder, cfg: StudyConfig, out: Path, db: Path | None = None) -> int:
    """The local answers as a batch results CSV (the format ``study analyze`` reads); returns rows."""
    path = Path(db) if db else db_path(run)
    if not path.exists():
        raise EvalkitError(f"{path}: no local study database (run `evalkit study serve {run.root}` first)")
    rows = []
    for a in StudyDB(path).submitted():
        accept = datetime.fromisoformat(a["accept_time"])
        submit = datetime.fromisoformat(a["submit_time"])
        rows.append({"HITId": a["hit_id"], "Title": cfg.title, "Description": cfg.description, "Keywords": cfg.keywords,
                     "Reward": "$0.00", "MaxAssignments": cfg.workers, "RequesterAnnotation": LOCAL_MARK,
                     "AssignmentId": a["assignment_id"], "WorkerId": a["participant_id"],
                     "AssignmentStatus": "Submitted", "AcceptTime": accept, "SubmitTime": submit,
                     "WorkTimeInSeconds": int((submit - accept).total_seconds()), "Input.hit_id": a["hit_id"],
                     "Answer.responses": a["responses"]})  # fmt: skip
    write_batch_csv(out, rows)
    return len(rows)


# ----------------------------------------------------------------------------------------------
# HTTP


def _protocol_class(head_timeout: float):
    """uvicorn's h11 protocol with a deadline for each request head: a client that opens a
    connection and sends its request line and headers a byte at a time is cut off after
    ``head_timeout`` seconds (uvicorn itself only times out idle keep-alive connections)."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class HeadTimeoutProtocol(H11Protocol):

        def _arm_head_timer(self) -> None:
            cycle = self.cycle
            timer = getattr(self, "_head_timer", None)
            if timer is not None:
                timer.cancel()

            def expire() -> None:
                if self.cycle is cycle and not self.transport.is_closing():  # no new request head arrived
                    if cycle is None or cycle.response_complete:
                        self.transport.write(b"HTTP/1.1 408 Request Timeout\r\ncontent-length: 0\r\n"
                                             b"connection: close\r\n\r\n")  # fmt: skip
                    self.transport.close()

            self._head_timer = self.loop.call_later(head_timeout, expire)

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm_head_timer()

        def on_response_complete(self) -> None:
            self._arm_head_timer()
            super().on_response_complete()

        def connection_lost(self, exc) -> None:
            timer = getattr(self, "_head_timer", None)
            if timer is not None:
                timer.cancel()
            super().connection_lost(exc)

    return HeadTimeoutProtocol


class StudyServer:
    """The study on ``http://host:port/``; ``port=0`` picks a free port (see :attr:`url`).

    Each browser gets a random participant id (a cookie) and is never asked for a name; it is sent
    to the HIT with the fewest assignments among those it has not done, so every pair collects its
    workers evenly. Videos come from ``renders/`` with byte ranges (browsers seek and loop with them)."""

    def __init__(self, run: RunFolder, cfg: StudyConfig, *, host: str = "127.0.0.1", port: int = 8000,
                 db: Path | None = None, quiet: bool = False, max_connections: int = MAX_CONNECTIONS,
                 threads: int = THREADS, head_timeout: float = HEAD_TIMEOUT, body_timeout: float = BODY_TIMEOUT,
                 clock: Callable[[], datetime] = _utcnow):  # fmt: skip
        from study.build import manifest_path

        self.run, self.cfg, self.quiet = run, cfg, quiet
        self.max_connections, self.threads = max_connections, threads
        self.head_timeout, self.body_timeout = head_timeout, body_timeout
        self.manifest: list[Comparison] = read_manifest(manifest_path(run))
        self.hits: dict[str, list[Comparison]] = {}
        for c in self.manifest:
            self.hits.setdefault(c.hit_id, []).append(c)
        self.hit_ids = list(self.hits)
        _open_files_for(max_connections)
        self.db = StudyDB(db or db_path(run), timeout=cfg.assignment_timeout, clock=clock)
        self.media = Media(run, "/media")
        self.renders = run.renders_dir.resolve()
        self._pages: dict[str, str] = {}
        self._lock = threading.Lock()
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.socket = socket.socket(family, socket.SOCK_STREAM)
        self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.socket.bind((host, port))
        except (OSError, OverflowError) as exc:
            self.socket.close()
            raise EvalkitError(f"cannot listen on {host}:{port}: {getattr(exc, 'strerror', None) or exc}") from None
        self.socket.listen(2048)
        self.app = _make_app(self)
        self._server = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.socket.getsockname()[:2]
        return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"

    def page(self, hit_id: str, token: str = "") -> bytes:
        """The HIT's page; ``token`` (an open assignment's) goes into its form."""
        with self._lock:
            if hit_id not in self._pages:
                self._pages[hit_id] = render_hit(self.hits[hit_id], self.media, self.cfg, mode="local",
                                                 submit_url="/submit", token=TOKEN_MARK)  # fmt: skip
            text = self._pages[hit_id]
        return text.replace(TOKEN_MARK, token).encode("utf-8")

    def _uvicorn(self):
        import uvicorn

        # limit_concurrency counts the connection asking too: one more than the connections served
        config = uvicorn.Config(self.app, http=_protocol_class(self.head_timeout), lifespan="off", ws="none",
                                limit_concurrency=self.max_connections + 1, backlog=2048,
                                timeout_keep_alive=KEEP_ALIVE, h11_max_incomplete_event_size=MAX_HEAD,
                                log_level="warning" if self.quiet else "info", access_log=not self.quiet,
                                log_config=None if self.quiet else uvicorn.config.LOGGING_CONFIG,
                                server_header=False, timeout_graceful_shutdown=5)  # fmt: skip
        return uvicorn.Server(config)

    def serve_forever(self) -> None:
        """Serve until Ctrl-C (or :meth:`shutdown` from another thread)."""
        self._server = self._uvicorn()
        try:
            self._server.run(sockets=[self.socket])
        finally:
            self.socket.close()

    def start(self) -> threading.Thread:
        """Serve in a background thread (tests, notebooks); stop with :meth:`shutdown`."""
        import time

        self._server = self._uvicorn()
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self.socket]},
                                        name="evalkit-study-server", daemon=True)  # fmt: skip
        self._thread.start()
        deadline = time.monotonic() + 30
        while not self._server.started and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        if not self._server.started:
            raise EvalkitError(f"the study server on {self.url} did not start")
        return self._thread

    def shutdown(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(30)
        self.socket.close()


_MESSAGE = environment().from_string("""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{{ title }}</title>
<style>body{margin:0;background:#f4f6f9;color:#1d2430;
font:16px/1.5 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif}
.card{max-width:640px;margin:80px auto;background:#fff;border:1px solid #d9dee7;border-radius:10px;padding:28px 32px}
h1{font-size:22px;margin:0 0 12px}.btn{display:inline-block;margin-top:12px;padding:10px 26px;border-radius:8px;
background:#2f6fde;color:#fff;text-decoration:none;font-weight:600}</style></head>
<body><div class="card"><h1>{{ heading }}</h1><p>{{ text }}</p>
{% if link %}<a class="btn" id="go" href="{{ link }}">{{ link_text }}</a>{% endif %}</div></body></html>
""")


class _Refused(Exception):
    """A request answered with a message page (status, heading, text) and, when ``close``, the
    connection closed after it (its body may be unread)."""

    def __init__(self, status: int, heading: str, text: str, *, close: bool = False):
        super().__init__(text)
        self.status, self.heading, self.text, self.close = status, heading, text, close


def _make_app(study: StudyServer):
    import anyio
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, HTMLResponse, RedirectResponse, Response
    from starlette.routing import Route

    limiter: list[anyio.CapacityLimiter] = []

    async def blocking(fn, *args):
        if not limiter:  # made inside the event loop, once
            limiter.append(anyio.CapacityLimiter(study.threads))
        return await anyio.to_thread.run_sync(fn, *args, limiter=limiter[0])

    def message(status: int, heading: str, text: str, link: str = "", link_text: str = "", *,
                close: bool = False, headers: dict[str, str] | None = None) -> HTMLResponse:  # fmt: skip
        body = _MESSAGE.render(title=study.cfg.title, heading=heading, text=text, link=link, link_text=link_text)
        h = {"Cache-Control": "no-store"} | (headers or {})
        if close:
            h["Connection"] = "close"
        return HTMLResponse(body, status_code=status, headers=h)

    async def participant(request: Request) -> str | None:
        value = request.cookies.get(COOKIE, "")
        if _PARTICIPANT.fullmatch(value) and await blocking(study.db.has_participant, value):
            return value
        return None

    async def index(request: Request) -> Response:
        n = len(study.hits[study.hit_ids[0]])
        return message(200, study.cfg.title, f"Thank you for taking part. You will compare pairs of furnished rooms "
                       f"({n} comparisons, a few minutes). No name or contact details are asked for.",
                       "/start", "Begin")  # fmt: skip

    async def start(request: Request) -> Response:
        pid = await participant(request)
        headers = {}
        if pid is None:
            pid = await blocking(study.db.new_participant)
            headers["Set-Cookie"] = f"{COOKIE}={pid}; Path=/; HttpOnly; SameSite=Lax"
        ticket = await blocking(study.db.assign, pid, study.hit_ids, study.cfg.workers)
        if ticket is None:
            return message(200, "All done", "There are no more comparisons for you in this study. Thank you!",
                           headers=headers)  # fmt: skip
        response = RedirectResponse(f"/hit/{ticket.hit_id}?assignmentId={ticket.assignment_id}", status_code=303,
                                    headers={"Cache-Control": "no-store"})  # fmt: skip
        if "Set-Cookie" in headers:
            response.headers["Set-Cookie"] = headers["Set-Cookie"]
        return response

    async def hit(request: Request) -> Response:
        hit_id = request.path_params["hit"]
        if hit_id not in study.hits:
            return message(404, "Not found", "There is no such HIT in this study.")
        aid = request.query_params.get("assignmentId", "")
        token = ""
        if aid and aid != "ASSIGNMENT_ID_NOT_AVAILABLE":  # without one the page is a preview
            a = await blocking(study.db.assignment, aid) if _ASSIGNMENT.fullmatch(aid) else None
            if a is None or a["hit_id"] != hit_id:
                return message(404, "Not found", "There is no such assignment in this study.", "/start", "Begin")
            if a["participant_id"] != await participant(request):
                return message(403, "Not yours", "This set of comparisons was given to another participant. "
                               "Start your own below.", "/start", "Begin")  # fmt: skip
            if a["status"] == "Submitted":
                return message(200, "Already done", "Your answers to this set are saved.", "/start", "Another set")
            token = a["token"]
        page = await blocking(study.page, hit_id, token)
        return Response(page, media_type="text/html; charset=utf-8", headers={"Cache-Control": "no-store"})

    async def media(request: Request) -> Response:
        rel = request.path_params["path"]
        target = await blocking(_media_file, study.renders, rel)
        if target is None:
            return message(404, "Not found", "No such file.")
        ctype = MEDIA_TYPES.get(target.suffix.lower())
        return FileResponse(target, media_type=ctype, headers={"Cache-Control": "max-age=3600"})

    async def favicon(request: Request) -> Response:
        return Response(b"", status_code=204, media_type="image/x-icon")

    async def status(request: Request) -> Response:
        c = await blocking(study.db.counts)
        need = len(study.hit_ids) * study.cfg.workers
        return message(200, "Study status", f"{c['submitted']} of {need} assignments submitted, {c['open']} open "
                       f"(in progress), {c['released']} released (not submitted within "
                       f"{study.cfg.assignment_timeout} s), {c['participants']} participants.")  # fmt: skip

    async def submit(request: Request) -> Response:
        try:
            return await _submit(request)
        except _Refused as r:
            return message(r.status, r.heading, r.text, close=r.close)

    async def _body(request: Request) -> bytes:
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY):
            raise _Refused(413, "Too large", "The submission is larger than this study accepts.", close=True)
        chunks, size = [], 0
        try:
            async with asyncio.timeout(study.body_timeout):
                async for chunk in request.stream():
                    size += len(chunk)
                    if size > MAX_BODY:
                        raise _Refused(413, "Too large", "The submission is larger than this study accepts.",
                                       close=True)  # fmt: skip
                    chunks.append(chunk)
        except TimeoutError:
            raise _Refused(408, "Too slow", "The submission did not arrive in time; please send it again.",
                           close=True) from None  # fmt: skip
        return b"".join(chunks)

    async def _submit(request: Request) -> Response:
        origin = request.headers.get("origin")
        if origin is not None and origin != f"{request.url.scheme}://{request.headers.get('host', '')}":
            raise _Refused(403, "Not accepted", "This form was sent from another site.", close=True)
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype not in ("application/x-www-form-urlencoded", ""):
            raise _Refused(415, "Not accepted", "Submissions are sent as an HTML form.", close=True)
        body = await _body(request)
        try:
            form = parse_qs(body.decode("utf-8"), keep_blank_values=True, errors="strict", max_num_fields=10)
        except (UnicodeDecodeError, ValueError):
            raise _Refused(400, "Not accepted", "The submission is not a readable form.") from None
        aid, token, text = ((form.get(k) or [""])[0] for k in ("assignmentId", "token", "responses"))
        if any("\x00" in v for v in (aid, token, text)):
            raise _Refused(400, "Not accepted", "The submission holds a NUL character.")
        if not aid or aid == "ASSIGNMENT_ID_NOT_AVAILABLE":
            raise _Refused(400, "Not accepted", "Nothing to submit: this page was not started as an assignment "
                           "(begin at the study's start page).")  # fmt: skip
        a = await blocking(study.db.assignment, aid) if _ASSIGNMENT.fullmatch(aid) else None
        if a is None:
            raise _Refused(400, "Not accepted", "This page was not started from the study server.")
        try:
            records = COMPARISON.parse_responses(text)
        except ValueError as exc:
            raise _Refused(400, "Not accepted", f"The answers could not be read: {exc}") from None
        want = {c.cid for c in study.hits[a["hit_id"]]}
        if {r["cid"] for r in records} != want:
            raise _Refused(400, "Not accepted", "The answers do not match the comparisons of this page.")
        pid = await participant(request)
        state = await blocking(study.db.submit, aid, pid, token, text, study.cfg.workers)
        if state == "foreign":
            raise _Refused(403, "Not accepted", "This assignment belongs to another participant; nothing was saved.")
        if state == "expired":
            raise _Refused(410, "Time ran out", "This assignment was not submitted in time and its place went to "
                           "another participant; nothing was saved.")  # fmt: skip
        if state == "unknown":
            raise _Refused(400, "Not accepted", "This page was not started from the study server.")
        what = "Your answers are saved." if state == "stored" else "Your answers were already saved."
        return message(200, "Thank you!", f"{what} You may take another set of comparisons or close this window.",
                       "/start", "Another set")  # fmt: skip

    async def not_found(request: Request, exc: Exception) -> Response:
        return message(404, "Not found", "There is nothing at this address.")

    async def not_allowed(request: Request, exc: Exception) -> Response:
        return message(405, "Not allowed", "This address does not take that kind of request.", close=True)

    async def failed(request: Request, exc: Exception) -> Response:
        logging.getLogger("evalkit.study").exception("request failed: %s", request.url.path)
        return message(500, "Server error", "Something went wrong on the study server; please tell the researcher.")

    routes = [Route("/", index), Route("/start", start), Route("/hit/{hit}", hit),
              Route("/media/{path:path}", media), Route("/favicon.ico", favicon), Route("/status", status),
              Route("/submit", submit, methods=["POST"])]  # fmt: skip
    return Starlette(routes=routes, exception_handlers={404: not_found, 405: not_allowed, 500: failed})


def _open_files_for(connections: int) -> None:
    """Each connection is an open file: raise this process's soft limit to fit them (up to the hard
    limit), or say how far it can go."""
    import resource

    want = connections + 256  # the database, videos being sent, the rest of the process
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= want:
        return
    if hard != resource.RLIM_INFINITY and hard < want:
        raise EvalkitError(f"--max-connections {connections}: this system allows {hard} open files per process; "
                           f"use at most {max(1, hard - 256)} or raise the limit (ulimit -n)")  # fmt: skip
    resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))


def _media_file(renders: Path, rel: str) -> Path | None:
    """The file ``rel`` names inside ``renders/``, or ``None``: a NUL, an over-long name, ``..``,
    a link leading outside, or anything the file system refuses is simply not found."""
    if not rel or len(rel) > MAX_PATH or "\x00" in rel or "\\" in rel:
        return None
    parts = rel.split("/")
    if any(p in ("", ".", "..") or len(p.encode("utf-8", "replace")) > 255 for p in parts):
        return None
    try:
        target = (renders / rel).resolve()
        if not target.is_relative_to(renders) or not target.is_file():
            return None
    except (OSError, ValueError):
        return None
    return target
