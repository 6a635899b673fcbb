"""Mechanical Turk publishing and collecting.

Amazon's servers cannot be reached from here (and a test must never spend money), so these tests
use botocore's Stubber: it checks every request against the real MTurk API model (operation names,
parameter names and types) and answers with the responses given below. No request leaves the process.
"""

from __future__ import annotations

import html
import json
from datetime import UTC, datetime, timedelta

import boto3
import pytest
from botocore.stub import Stubber
from studyrun import make_run, study_config

from evalkit.errors import EvalkitError
from study.analysis import Settings, analyze
from study.build import build_study
from study.design import file_hash, read_manifest
from study.mturk import (
    QUAL_APPROVAL_RATE,
    QUAL_LOCALE,
    QUAL_MASTERS,
    QUAL_NUMBER_APPROVED,
    SANDBOX_ENDPOINT,
    collect,
    cost,
    publish,
    qualification_requirements,
    read_published,
)
from study.results import read_results

MEDIA = {"media_base_url": "https://media.example.org/renders"}


def _client():
    return boto3.client("mturk", region_name="us-east-1", endpoint_url=SANDBOX_ENDPOINT,
                        aws_access_key_id="stub", aws_secret_access_key="stub")  # fmt: skip


@pytest.fixture
def run(tmp_path):
    run = make_run(tmp_path / "run", media=False, floor_plans=("bedroom-0001", "bedroom-0002"), variations=1,
                   study=MEDIA)  # fmt: skip
    build_study(run, allow_missing_media=True)
    return run


def _create_params(run, cfg, hit_id):
    return {"Title": cfg.title, "Description": cfg.description, "Keywords": cfg.keywords, "Reward": cfg.reward,
            "MaxAssignments": cfg.workers, "LifetimeInSeconds": cfg.lifetime_seconds,
            "AssignmentDurationInSeconds": cfg.duration_seconds,
            "AutoApprovalDelayInSeconds": cfg.auto_approval_delay_seconds,
            "Question": (run.study_dir / "hits" / f"{hit_id}.xml").read_text(),
            "QualificationRequirements": qualification_requirements(cfg, False),
            "RequesterAnnotation": f"evalkit:{hit_id}",  # a retry with the same token cannot create a duplicate
            "UniqueRequestToken": f"evalkit-{file_hash(run.study_dir / 'manifest.csv')[:20]}-{hit_id}"}  # fmt: skip


def _hit(n):
    return {"HIT": {"HITId": f"3HIT{n:026d}", "HITGroupId": f"3GRP{n:026d}", "HITTypeId": "3TYPE",
                    "CreationTime": datetime(2024, 1, 1, tzinfo=UTC), "MaxAssignments": 3}}  # fmt: skip


def test_qualifications_and_cost():
    cfg = study_config(min_approval_rate=98, min_approved=1000, locales=["US", "GB"], masters=True)
    reqs = qualification_requirements(cfg, production=False)
    assert [r["QualificationTypeId"] for r in reqs] == [QUAL_APPROVAL_RATE, QUAL_NUMBER_APPROVED, QUAL_LOCALE,
                                                         QUAL_MASTERS["sandbox"]]  # fmt: skip
    assert reqs[0]["IntegerValues"] == [98] and reqs[1]["Comparator"] == "GreaterThanOrEqualTo"
    assert reqs[2] == {"QualificationTypeId": QUAL_LOCALE, "Comparator": "In", "ActionsGuarded": "Accept",
                       "LocaleValues": [{"Country": "US"}, {"Country": "GB"}]}  # fmt: skip
    assert qualification_requirements(cfg, production=True)[3]["QualificationTypeId"] == QUAL_MASTERS["production"]
    assert qualification_requirements(study_config(min_approval_rate=0, min_approved=0, locales=[]), False) == []
    c = cost(study_config(workers=10, reward="1.00"), 2)  # 20 assignments, 20 % + 20 % for 10+ assignments
    assert (str(c["rewards"]), str(c["fees"]), str(c["total"])) == ("20.00", "8.00", "28.00")


def test_publish_creates_each_hit_once_and_resumes(run):
    cfg = study_config(**MEDIA)
    client = _client()
    hits = list(dict.fromkeys(c.hit_id for c in read_manifest(run.study_dir / "manifest.csv")))
    assert len(hits) == 2
    with Stubber(client) as stub:
        stub.add_response("create_hit", _hit(1), _create_params(run, cfg, hits[0]))
        stub.add_client_error("create_hit", "ServiceUnavailable", "MTurk is down for maintenance", 503)
        with pytest.raises(EvalkitError, match="Mechanical Turk refused creating hit-002: MTurk is down"):
            publish(run, cfg, client, log=lambda _: None)
        stub.assert_no_pending_responses()
    assert [p.hit_id for p in read_published(run)] == ["hit-001"]  # kept although the run failed
    with Stubber(client) as stub:
        stub.add_response("create_hit", _hit(2), _create_params(run, cfg, hits[1]))
        created = publish(run, cfg, client, log=lambda _: None)
        stub.assert_no_pending_responses()
    assert [p.hit_id for p in created] == ["hit-002"]
    with Stubber(client):  # nothing queued: any request would fail the test
        assert publish(run, cfg, client, log=lambda _: None) == []
    rows = read_published(run)
    assert [(p.hit_id, p.mturk_hit_id, p.endpoint) for p in rows] == [
        ("hit-001", _hit(1)["HIT"]["HITId"], SANDBOX_ENDPOINT), ("hit-002", _hit(2)["HIT"]["HITId"], SANDBOX_ENDPOINT)]


def test_production_needs_confirmation_and_production_pages(run, tmp_path):
    cfg = study_config(**MEDIA)
    stub = Stubber(_client())
    with stub, pytest.raises(EvalkitError, match=r"built for the other endpoint; set \[study\] sandbox = false"):
        publish(run, cfg, stub.client, production=True, confirm=True, log=lambda _: None)
    prod = make_run(tmp_path / "prod", media=False, floor_plans=("bedroom-0001",), variations=1,
                    study=MEDIA | {"sandbox": False})  # fmt: skip
    build_study(prod, allow_missing_media=True)
    cfg_prod = study_config(**MEDIA, sandbox=False)
    with Stubber(_client()) as stub:
        with pytest.raises(EvalkitError, match=r"production costs \$\d+\.\d\d: add --confirm"):
            publish(prod, cfg_prod, stub.client, production=True, log=lambda _: None)
        with pytest.raises(EvalkitError, match="built for the other endpoint; set \\[study\\] sandbox = true"):
            publish(prod, cfg_prod, stub.client, production=False, log=lambda _: None)
    bare = make_run(tmp_path / "bare", media=False)
    build_study(bare, allow_missing_media=True)  # no media_base_url: no XML pages
    with pytest.raises(EvalkitError, match="hit-001.xml: missing; set \\[study\\] media_base_url"):
        publish(bare, study_config(), _client(), log=lambda _: None)


def _qfa(responses: str) -> str:
    ns = "http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/2005-10-01/QuestionFormAnswers.xsd"
    return (f'<?xml version="1.0" encoding="ASCII"?><QuestionFormAnswers xmlns="{ns}"><Answer>'
            f"<QuestionIdentifier>responses</QuestionIdentifier><FreeText>{html.escape(responses, quote=False)}"
            "</FreeText></Answer></QuestionFormAnswers>")  # fmt: skip


def test_collect_follows_pages_into_the_results_format(run):
    cfg = study_config(**MEDIA)
    client = _client()
    with Stubber(client) as stub:
        stub.add_response("create_hit", _hit(1), _create_params(run, cfg, "hit-001"))
        stub.add_response("create_hit", _hit(2), _create_params(run, cfg, "hit-002"))
        publish(run, cfg, client, log=lambda _: None)
    manifest = read_manifest(run.study_dir / "manifest.csv")
    t0 = datetime(2024, 1, 2, 10, 0, tzinfo=UTC)

    def assignment(n, hit_id, mturk, worker, status="Submitted"):
        oriented = {0: 3, 1: 1}  # generated slightly worse; the random sentinel much worse
        recs = [{"cid": c.cid, "choice": oriented[c.sentinel] if c.gt_side == "A" else 8 - oriented[c.sentinel],
                 "rt_ms": 11000} for c in manifest if c.hit_id == hit_id]  # fmt: skip
        return {"AssignmentId": f"3ASG{n:026d}", "WorkerId": worker, "HITId": mturk, "AssignmentStatus": status,
                "AcceptTime": t0, "SubmitTime": t0 + timedelta(seconds=95),
                "Answer": _qfa(json.dumps(recs))}  # fmt: skip

    h1, h2 = _hit(1)["HIT"]["HITId"], _hit(2)["HIT"]["HITId"]
    statuses = ["Submitted", "Approved", "Rejected"]
    with Stubber(client) as stub:
        stub.add_response("list_assignments_for_hit", {"NextToken": "page2", "NumResults": 2, "Assignments": [
            assignment(1, "hit-001", h1, "AWORKERONE"), assignment(2, "hit-001", h1, "AWORKERTWO")]},
            {"HITId": h1, "AssignmentStatuses": statuses, "MaxResults": 100})  # fmt: skip
        stub.add_response("list_assignments_for_hit", {"NumResults": 1, "Assignments": [
            assignment(3, "hit-001", h1, "AWORKERTHREE", "Rejected")]},
            {"HITId": h1, "AssignmentStatuses": statuses, "MaxResults": 100, "NextToken": "page2"})  # fmt: skip
        stub.add_response("list_assignments_for_hit", {"NumResults": 1, "Assignments": [
            assignment(4, "hit-002", h2, "AWORKERONE")]},
            {"HITId": h2, "AssignmentStatuses": statuses, "MaxResults": 100})  # fmt: skip
        out, raw = collect(run, cfg, client, log=lambda _: None)
        stub.assert_no_pending_responses()
    assert out.name == "sandbox_results.csv" and raw.suffix == ".jsonl"
    for files in ([out], [raw], [out, raw]):  # the CSV and the API's own records read alike (and merge)
        res = read_results(files)
        assert sorted(a.worker_id for a in res.assignments) == ["AWORKERONE", "AWORKERONE", "AWORKERTWO"]
        assert res.rejected == (2 if len(files) == 2 else 1)
        assert {a.hit_id for a in res.assignments} == {"hit-001", "hit-002"}
        assert all(a.work_seconds == 95 for a in res.assignments)
    a = analyze(manifest, read_results([out]), Settings(bootstrap=50))
    assert a.notes["assignments"] == 3 and a.notes["data"] == "real"
    assert not any("AWORKER" in w for w in a.workers["worker"])
    assert a.realism["realism"].tolist() == pytest.approx([-1 / 3, -1 / 3])
