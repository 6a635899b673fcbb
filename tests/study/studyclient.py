"""A plain HTTP/1.1 client on raw sockets for the study server's load and limit tests: many
participants on 127.0.0.1 at once (asyncio, one connection each), and single hand-made requests
whose bytes and timing the test controls (oversized, truncated, slow)."""

from __future__ import annotations

import asyncio
import contextlib
import re
import resource
import socket
import time
import urllib.parse
from dataclasses import dataclass, field

TOKEN = re.compile(r'name="token" id="token" value="([0-9a-f]*)"')


@dataclass
class Reply:
    status: int | None  # None: the connection closed (or reset) without a response
    headers: dict[str, str] = field(default_factory=dict)
    body: bytes = b""


def parse_reply(data: bytes | None) -> Reply:
    if not data:
        return Reply(None)
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers: dict[str, str] = {}
    for line in lines[1:]:
        k, _, v = line.partition(":")
        headers[k.strip().lower()] = (headers.get(k.strip().lower(), "") + "\n" + v.strip()).lstrip("\n")
    return Reply(status, headers, body)


def request(port: int, method: str, target: str, *, cookie: str = "", body: bytes = b"",
            headers: dict[str, str] | None = None) -> bytes:  # fmt: skip
    """The bytes of one request that asks the server to close the connection after it."""
    h = {"Host": f"127.0.0.1:{port}", "Connection": "close"}
    if cookie:
        h["Cookie"] = cookie
    if method == "POST":
        h |= {"Content-Type": "application/x-www-form-urlencoded", "Content-Length": str(len(body)),
              "Origin": f"http://127.0.0.1:{port}"}  # fmt: skip
    h |= headers or {}
    return (f"{method} {target} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in h.items()) + "\r\n").encode() + body


def form(**fields: str) -> bytes:
    return urllib.parse.urlencode(fields).encode()


def raise_fd_limit(n: int) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = n if hard == resource.RLIM_INFINITY else min(n, hard)
    if soft != resource.RLIM_INFINITY and soft < want:
        resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))


async def _exchange(port: int, raws: list[bytes], timeout: float) -> list[Reply]:
    """Open one connection per request, then write every request in the same turn of the event loop
    (as near the same instant as one client machine gets), and read each reply to the end."""
    conns = await asyncio.gather(*(asyncio.open_connection("127.0.0.1", port) for _ in raws))
    for (_, writer), raw in zip(conns, raws, strict=True):
        writer.write(raw)

    async def finish(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> bytes | None:
        try:
            return await reader.read()
        except (ConnectionResetError, BrokenPipeError):
            return None
        finally:
            writer.close()

    datas = await asyncio.wait_for(asyncio.gather(*(finish(r, w) for r, w in conns)), timeout)
    return [parse_reply(d) for d in datas]


def all_at_once(port: int, raws: list[bytes], timeout: float = 60) -> list[Reply]:
    raise_fd_limit(4 * len(raws) + 256)
    return asyncio.run(_exchange(port, raws, timeout))


@dataclass
class Participant:
    cookie: str
    hit: str
    assignment: str
    token: str


def begin(port: int, n: int, batch: int = 400) -> list[Participant]:
    """``n`` new participants: each starts (gets a cookie and an assignment) and loads its page
    (the token in its form), ``batch`` of them at a time."""
    out: list[Participant] = []
    for start in range(0, n, batch):
        k = min(batch, n - start)
        starts = all_at_once(port, [request(port, "GET", "/start")] * k)
        assert all(r.status == 303 for r in starts), {r.status for r in starts}
        cookies = [r.headers["set-cookie"].split(";")[0] for r in starts]
        locations = [r.headers["location"] for r in starts]
        pages = all_at_once(port, [request(port, "GET", loc, cookie=c) for loc, c in zip(locations, cookies,
                                                                                           strict=True)])  # fmt: skip
        for cookie, loc, page in zip(cookies, locations, pages, strict=True):
            assert page.status == 200, page.status
            url = urllib.parse.urlsplit(loc)
            aid = urllib.parse.parse_qs(url.query)["assignmentId"][0]
            token = TOKEN.search(page.body.decode()).group(1)
            out.append(Participant(cookie, url.path.rsplit("/", 1)[1], aid, token))
    return out


def submission(port: int, p: Participant, responses: str) -> bytes:
    return request(port, "POST", "/submit", cookie=p.cookie,
                   body=form(assignmentId=p.assignment, token=p.token, responses=responses))  # fmt: skip


def raw_exchange(port: int, data: bytes, *, pause_after: int | None = None, wait: float = 0.0,
                 timeout: float = 10.0) -> tuple[bytes, bool, float]:  # fmt: skip
    """Send ``data`` on one connection (the first ``pause_after`` bytes, then ``wait`` seconds, then
    the rest, unless the server closed first); returns (everything received, whether the server
    closed the connection, seconds until it did)."""
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        head = data if pause_after is None else data[:pause_after]
        s.sendall(head)
        if pause_after is not None:
            time.sleep(wait)
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                s.sendall(data[pause_after:])
        got = b""
        closed = False
        try:
            while True:
                chunk = s.recv(65536)
                if not chunk:
                    closed = True
                    break
                got += chunk
        except TimeoutError:
            pass
        except ConnectionResetError:
            closed = True
    return got, closed, time.monotonic() - t0
