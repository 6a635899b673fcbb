"""The local study server: SQLite store (WAL, one transaction per submission, no duplicates),
balanced HIT assignment, media with byte ranges, export; and in headless Chromium, a participant
doing a whole HIT, the preview that blocks answering, Next disabled until an answer."""

from __future__ import annotations

import http.cookiejar
import json
import re
import sqlite3
import threading
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from studyrun import launch_chromium, make_run, study_config

from study.analysis import Settings, analyze
from study.build import build_study
from study.design import read_manifest
from study.pseudonyms import load_salt
from study.results import read_batch_csv
from study.server import StudyDB, StudyServer, export

SCREENSHOT = Path("/tmp/evalkit_study_hit.png")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    run = make_run(root / "run", video_cache=root)
    build_study(run)
    return run


@pytest.fixture
def server(built, tmp_path):
    srv = StudyServer(built, study_config(), port=0, db=tmp_path / "study.sqlite", quiet=True)
    srv.start()
    yield srv
    srv.shutdown()


def _opener():
    return urllib.request.build_opener(urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar()))


def _start(server, opener):
    """Begin as a participant: the redirect names the HIT and the assignment."""
    with opener.open(server.url + "/start") as resp:
        url = urllib.parse.urlsplit(resp.url)
    return url.path.rsplit("/", 1)[1], urllib.parse.parse_qs(url.query)["assignmentId"][0]


TOKEN = re.compile(r'name="token" id="token" value="([0-9a-f]*)"')


def _token(server, opener, hit, aid):
    """The token in the form of the participant's page (what the browser posts back)."""
    with opener.open(f"{server.url}/hit/{hit}?assignmentId={aid}") as resp:
        return TOKEN.search(resp.read().decode()).group(1)


def _answers(server, hit, oriented=3, rt_ms=12000):
    """Answers of an attentive participant: the generated scene ``oriented`` on the 1..7 scale turned
    towards it, the random sentinel much worse than the ground truth."""
    def choice(c):
        o = 1 if c.sentinel else oriented
        return o if c.gt_side == "A" else 8 - o

    return json.dumps([{"cid": c.cid, "choice": choice(c), "rt_ms": rt_ms} for c in server.hits[hit]])


def _post(server, opener, aid, responses, token=None, hit=None, headers=None):
    """Submit as the participant of ``opener``; ``token=None`` takes the one from their page."""
    if token is None:
        a = server.db.assignment(aid)
        token = _token(server, opener, hit or a["hit_id"], aid) if a else ""
    body = urllib.parse.urlencode({"assignmentId": aid, "responses": responses, "token": token}).encode()
    try:
        with opener.open(urllib.request.Request(server.url + "/submit", data=body, headers=headers or {})) as resp:
            return resp.status, resp.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode()


def test_database_is_wal_and_submissions_are_idempotent(tmp_path):
    db = StudyDB(tmp_path / "s.sqlite")
    with sqlite3.connect(db.path) as con:
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    pid = db.new_participant()
    tk = db.assign(pid, ["h1", "h2"], workers=1)
    assert tk.hit_id == "h1" and db.assign(pid, ["h1", "h2"], workers=1) == tk  # the open one again
    results = []
    threads = [threading.Thread(target=lambda: results.append(db.submit(tk.assignment_id, pid, tk.token, "[]", 1)))
               for _ in range(8)]  # fmt: skip
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == ["already"] * 7 + ["stored"]  # racing resubmissions: stored once
    assert len(db.submitted()) == 1
    other = db.new_participant()
    assert db.assign(other, ["h1", "h2"], workers=1).hit_id == "h2"  # h1 has its one worker
    assert db.assign(db.new_participant(), ["h1", "h2"], workers=1) is None  # h2's one slot is open: held
    assert db.counts() == {"participants": 3, "submitted": 1, "open": 1, "released": 0}


def test_participants_are_spread_over_the_hits(server):
    taken = [_start(server, _opener())[0] for _ in range(len(server.hit_ids))]
    assert sorted(taken) == sorted(server.hit_ids)  # each new participant gets the least-loaded HIT


def test_submission_round_trip_and_export(server, built, tmp_path):
    opener = _opener()
    hit, aid = _start(server, opener)
    assert _start(server, opener) == (hit, aid)  # a reload keeps the participant's open assignment
    status, text = _post(server, opener, aid, _answers(server, hit)[:-1])
    assert status == 400 and "could not be read" in text
    wrong = json.dumps([{"cid": "hit-999-01", "choice": 4, "rt_ms": 1}])
    assert _post(server, opener, aid, wrong)[0] == 400
    assert _post(server, opener, "Lnotanassignment", _answers(server, hit))[0] == 400
    token = _token(server, opener, hit, aid)
    status, text = _post(server, opener, aid, _answers(server, hit), token)
    assert status == 200 and "Your answers are saved." in text
    status, text = _post(server, opener, aid, _answers(server, hit, oriented=7), token)  # the first one stands
    assert status == 200 and "already saved" in text
    rows = server.db.submitted()
    assert len(rows) == 1 and rows[0]["responses"] == _answers(server, hit)
    assert rows[0]["participant_id"].startswith("P-")
    next_hit, _ = _start(server, opener)
    assert next_hit != hit
    n = export(built, study_config(), tmp_path / "local.csv", db=server.db.path)
    res = read_batch_csv(tmp_path / "local.csv")
    assert n == 1 and res.assignments[0].kind == "local" and res.assignments[0].hit_id == hit
    manifest = read_manifest(built.study_dir / "manifest.csv")
    a = analyze(manifest, res, load_salt(built.study_dir), Settings(bootstrap=50))
    assert a.notes["data"] == "local" and a.notes["assignments"] == 1
    assert a.realism["realism"].tolist() == pytest.approx([-1 / 3] * len(a.realism))


def test_media_with_ranges_and_nothing_outside_renders(server, built):
    rel = "full/bedroom-0001__full__00.mp4"
    size = (built.renders_dir / rel).stat().st_size
    with urllib.request.urlopen(server.url + "/media/" + rel) as resp:
        assert resp.headers["Content-Type"] == "video/mp4" and resp.headers["Accept-Ranges"] == "bytes"
        assert len(resp.read()) == size
    req = urllib.request.Request(server.url + "/media/" + rel, headers={"Range": "bytes=10-29"})
    with urllib.request.urlopen(req) as resp:
        assert resp.status == 206 and resp.headers["Content-Range"] == f"bytes 10-29/{size}"
        assert resp.read() == (built.renders_dir / rel).read_bytes()[10:30]
    req = urllib.request.Request(server.url + "/media/" + rel, headers={"Range": "bytes=-16"})
    with urllib.request.urlopen(req) as resp:
        assert resp.read() == (built.renders_dir / rel).read_bytes()[-16:]
    req = urllib.request.Request(server.url + "/media/" + rel, headers={"Range": f"bytes={size}-"})
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req)
    assert err.value.code == 416
    for bad in ("/media/../config.toml", "/media/%2e%2e/config.toml", "/media/full/nothing.mp4", "/hit/hit-999"):
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(server.url + bad)
        assert err.value.code == 404, bad


@pytest.mark.slow
def test_a_participant_completes_a_hit_in_chromium(server):
    pw, browser = launch_chromium()
    try:
        page = browser.new_page(viewport={"width": 1280, "height": 860})
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(server.url + "/")
        page.click("#go")
        page.wait_for_url("**/hit/*?assignmentId=L*")
        aid = urllib.parse.parse_qs(urllib.parse.urlsplit(page.url).query)["assignmentId"][0]
        hit = urllib.parse.urlsplit(page.url).path.rsplit("/", 1)[1]
        assert page.is_disabled("#start")
        page.check("#consent-box")
        page.click("#start")
        n = len(server.hits[hit])
        chosen = []
        for i in range(n):
            assert page.text_content("#progress-text") == f"Comparison {i + 1} of {n}"
            assert page.is_disabled("#next")  # Next stays disabled until an answer is given
            page.wait_for_function("""() => { const v = [...document.querySelectorAll('.screen video')];
                return v.length === 2 && v.every(x => x.readyState >= 3 && !x.paused && x.currentTime > 0); }""")
            if i == 0:
                drift = page.evaluate("""() => { const v = [...document.querySelectorAll('.screen video')];
                    return Math.abs(v[0].currentTime - v[1].currentTime); }""")
                assert drift < 0.2  # the two scenes play in step
                page.screenshot(path=str(SCREENSHOT))
            choice = 1 + (i * 3) % 7
            if i % 2:
                page.keyboard.press(str(choice))
            else:
                page.click(f"#scale button[data-choice='{choice}']")
            chosen.append(choice)
            assert page.is_enabled("#next")
            assert page.get_attribute(f"#scale button[data-choice='{choice}']", "aria-pressed") == "true"
            page.click("#next")
        page.wait_for_selector("text=Your answers are saved.")
        assert not errors
        row = server.db.assignment(aid)
        assert row["status"] == "Submitted"
        records = json.loads(row["responses"])
        assert [r["cid"] for r in records] == [c.cid for c in server.hits[hit]]
        assert [r["choice"] for r in records] == chosen
        assert all(r["rt_ms"] > 0 for r in records)
    finally:
        browser.close()
        pw.stop()


@pytest.mark.slow
def test_preview_shows_the_task_but_blocks_answering(server):
    pw, browser = launch_chromium()
    try:
        page = browser.new_page()
        for url in (f"{server.url}/hit/hit-001", f"{server.url}/hit/hit-001?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE"):
            page.goto(url)
            assert page.is_visible("#preview-banner") and page.is_visible("#task")
            page.wait_for_function("() => document.querySelectorAll('.screen video').length === 2")
            assert page.is_disabled("#consent-box") and page.is_disabled("#start")
            assert all(b.is_disabled() for b in page.query_selector_all("#scale button"))
            page.keyboard.press("5")
            page.keyboard.press("Enter")
            assert page.query_selector_all("#scale button[aria-pressed='true']") == []
            assert page.is_disabled("#next") and page.evaluate("() => window.evalkitStudy.answered()") == 0
        assert server.db.counts()["submitted"] == 0
    finally:
        browser.close()
        pw.stop()
