"""Exports through the service: ``POST /v1/datasets/{name}/{scene}/export`` makes an export job that
publishes the labelled scene of ``labelled_service`` as COCO or Ref-LERF, read back by pycocotools
and by a loader of the documented layout (tests/export_readers.py); and the refusals (no token,
outside the token's prefixes, taken outputs, unknown formats and scenes) write nothing."""

from __future__ import annotations

import json
import os

from export_readers import check_coco, check_ref_lerf

from trackref3d.dataset import read_dataset


def _tree(root) -> set[str]:
    return {os.path.join(d, n) for d, dirs, files in os.walk(root) for n in dirs + files}


def _export(ls, body: dict, *, token: str | None = None, scene: str | None = None):
    """POST an export as ``token`` (the fixture's token when None, no token at all when "")."""
    path = f"/v1/datasets/{ls.dataset}/{scene or ls.scene}/export"
    return ls.service.api(path, "POST", token=ls.token if token is None else (token or None), body=body)


def test_export_jobs_publish_coco_and_ref_lerf(labelled_service, tmp_path):
    ls, s = labelled_service, labelled_service.service
    ds = read_dataset(str(ls.root / "datasets" / ls.dataset / ls.scene))
    # A token that reads the datasets and writes only its own exports folder, outside the fixture's
    # root: its jobs are not the fixture token's to see.
    exports = tmp_path / "exports"
    exporter = s.token(str(exports), read_only=(str(ls.root / "datasets"),), name="exporter")
    targets = {"coco": exports / "kitchen.json", "ref-lerf": exports / "kitchen-ref"}
    jobs = {}
    for fmt, out in targets.items():
        r = _export(ls, {"format": fmt, "out": str(out)}, token=exporter)
        assert r.status == 201, r.body
        job = r.json()
        assert job["kind"] == "export" and job["state"] == "queued" and job["outputs"]["export_uri"] == str(out)
        assert job["inputs"] == [str(ls.root / "datasets" / ls.dataset / ls.scene)]
        jobs[fmt] = job
    counts = {}
    for fmt, job in jobs.items():
        done = s.wait(exporter, job["id"])
        assert done["state"] == "succeeded", (done, s.api(f"/v1/jobs/{job['id']}/logs", token=exporter).body)
        assert done["progress"]["scenes"][0]["status"] == "published"
        assert done["progress"]["views_done"] == done["progress"]["views_total"] == len(ds.views)
        summary = json.loads(open(done["outputs"]["summary_uri"]).read())
        assert summary["uri"] == str(targets[fmt]) and summary["format"] == fmt
        assert os.path.dirname(done["outputs"]["summary_uri"]) == str(exports / "_jobs")
        counts[fmt] = summary["counts"]
        # Visible to the tokens that may read the output, and to no other.
        assert s.api(f"/v1/jobs/{job['id']}", token=ls.token).status == 404
    assert check_coco(targets["coco"], ds) == counts["coco"]
    assert check_ref_lerf(targets["ref-lerf"], ds) == counts["ref-lerf"]
    ids = {j["id"] for j in jobs.values()}
    assert ids <= {j["id"] for j in s.api("/v1/jobs", token=exporter).json()["jobs"]}
    assert not ids & {j["id"] for j in s.api("/v1/jobs", token=ls.token).json()["jobs"]}


def test_export_refusals_are_clear_and_write_nothing(labelled_service):
    ls, s = labelled_service, labelled_service.service
    exports = ls.root / "refused"
    taken = exports / "taken.json"
    folder = exports / "folder"
    folder.mkdir(parents=True)
    taken.write_text("{}")
    reader = s.token(str(ls.root / "reader"), read_only=(str(ls.root),), name="reader")  # reads the dataset, writes only reader/
    outsider = s.token(str(ls.root / "elsewhere"), name="outsider")  # writes its own prefix, reads no dataset
    jobs_before = s.api("/v1/jobs", token=ls.token).json()["total"]
    before = _tree(ls.root / "datasets") | _tree(exports)
    coco = {"format": "coco", "out": str(exports / "new.json")}
    cases = [
        # (token, scene, body, status, code, words in the message)
        ("", None, coco, 401, "unauthenticated", "no bearer token"),
        (reader, None, coco, 403, "forbidden", "out: token"),
        (
            outsider,
            None,
            {"format": "coco", "out": str(ls.root / "elsewhere" / "x.json")},
            403,
            "forbidden",
            "dataset 'kitchen-ds'",
        ),
        # The output's folder must be writable too: the job's summary is written there.
        (None, None, {"format": "coco", "out": str(ls.root)}, 403, "forbidden", "out's folder"),
        (None, "nope", coco, 404, "not_found", "is not a published scene"),
        (None, None, {"format": "voc", "out": str(exports / "x")}, 422, "invalid_request", "format"),
        (None, None, {"format": "coco", "out": "exports/x.json"}, 400, "bad_uri", "is not an absolute path"),
        (None, None, {"format": "coco", "out": str(exports / ".." / "x.json")}, 400, "bad_uri", "path traversal"),
        (None, None, {**coco, "bucket": "x"}, 422, "invalid_request", "bucket"),
        (None, None, {"format": "coco", "out": str(taken)}, 409, "export_exists", "send overwrite: true"),
        (None, None, {"format": "ref-lerf", "out": str(folder)}, 409, "export_exists", str(folder)),
        (None, None, {"format": "coco", "out": str(folder), "overwrite": True}, 422, "unprocessable", "is a folder"),
        (None, None, {"format": "ref-lerf", "out": str(taken), "overwrite": True}, 422, "unprocessable", "is a file"),
    ]
    for token, scene, body, status, code, words in cases:
        r = _export(ls, body, token=token, scene=scene)
        assert r.status == status and r.error["code"] == code and words in r.error["message"], (body, r.status, r.body)
    assert s.api(f"/v1/datasets/{ls.dataset}/{ls.scene}/export", token=ls.token).status == 405
    assert _tree(ls.root / "datasets") | _tree(exports) == before
    assert s.api("/v1/jobs", token=ls.token).json()["total"] == jobs_before
