"""The service refuses what it must, with a clear 4xx, and writes nothing when it does: no token,
a wrong or revoked token, storage outside the token's prefixes, ``..`` / relative / symlink
tricks, unknown schemes, malformed JSON and oversized bodies."""

from __future__ import annotations

import http.client
import json
import os
import subprocess

import pytest
from service_fixtures import CLI, Service, service_env

MAX_BODY = 4096


def tree(root) -> set[str]:
    return {os.path.join(d, n) for d, dirs, files in os.walk(root) for n in dirs + files}


@pytest.fixture(scope="module")
def guarded(ray_head, tmp_path_factory):
    """A service holding every job queued (nothing reaches Ray), tokens for team A (read-write
    team-a/, read-only shared/) and team B (team-b/), and an admin token over everything."""
    root = tmp_path_factory.mktemp("guarded")
    for d in ("team-a/scenes/s0", "team-b/scenes/s0", "team-b/datasets/ds-b", "shared/scenes/s0"):
        (root / d).mkdir(parents=True)
    os.symlink(root / "team-b", root / "team-a" / "escape")
    service = Service(root / "state", ray_head.dashboard, max_running_jobs=0, max_body_bytes=MAX_BODY).start()
    try:
        tokens = {
            "a": service.token(str(root / "team-a"), read_only=(str(root / "shared"),)),
            "b": service.token(str(root / "team-b")),
            "admin": service.token(str(root), name="admin"),
        }
        r = service.api(
            "/v1/datasets", "POST", token=tokens["b"], body={"name": "ds-b", "uri": str(root / "team-b/datasets/ds-b")}
        )
        assert r.status == 201, r.body
        yield {"service": service, "root": root, "tokens": tokens}
    finally:
        service.stop()


def label(root, inputs, out, **config):
    return {"kind": "label", "inputs": [str(i) for i in inputs], "config": {"out": str(out), "detector": "simulated", **config}}


def test_refused_requests_get_clear_errors_and_write_nothing(guarded):
    s, root, tok = guarded["service"], guarded["root"], guarded["tokens"]
    a_scene, b_scene = root / "team-a/scenes/s0", root / "team-b/scenes/s0"
    before = tree(root)
    jobs_before = s.api("/v1/jobs", token=tok["admin"]).json()["total"]
    cases = [
        # (token, method, path, body, status, code, words in the message)
        (None, "GET", "/v1/jobs", None, 401, "unauthenticated", "no bearer token"),
        (None, "POST", "/v1/jobs", label(root, [a_scene], root / "team-a/out"), 401, "unauthenticated", "no bearer token"),
        (None, "GET", "/v1/datasets", None, 401, "unauthenticated", ""),
        (None, "POST", "/v1/fields/ds-b:s0/query", {"text": "mug", "view": "0000"}, 401, "unauthenticated", ""),
        ("tr3d_not-a-token", "GET", "/v1/jobs", None, 401, "unauthenticated", "not accepted"),
        ("tr3d_not-a-token", "POST", "/v1/jobs", label(root, [a_scene], root / "team-a/out"), 401, "unauthenticated", ""),
        # outside the token's prefixes
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], root / "team-b/out"), 403, "forbidden", "may not write"),
        (tok["a"], "POST", "/v1/jobs", label(root, [b_scene], root / "team-a/out"), 403, "forbidden", "may not read"),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], root / "shared/out"), 403, "forbidden", "read-only"),
        (
            tok["a"],
            "POST",
            "/v1/jobs",
            label(root, [a_scene], root / "team-a/out", detector=f"simulated:{b_scene}"),
            403,
            "forbidden",
            "config.detector path",
        ),
        (tok["a"], "POST", "/v1/jobs", {"kind": "train", "inputs": [str(root / "team-b/datasets/ds-b")]}, 403, "forbidden", ""),
        (tok["a"], "POST", "/v1/jobs", {"kind": "train", "inputs": [str(root / "shared/scenes")]}, 403, "forbidden", "write"),
        (tok["a"], "GET", "/v1/datasets/ds-b/s0", None, 403, "forbidden", "ds-b"),
        (tok["a"], "GET", "/v1/datasets/ds-b/s0/views/0000/overlay.png", None, 403, "forbidden", ""),
        (tok["a"], "POST", "/v1/fields/ds-b:s0/query", {"text": "mug", "view": "0000"}, 403, "forbidden", ""),
        (tok["a"], "POST", "/v1/datasets", {"name": "mine", "uri": str(root / "team-b/datasets/ds-b")}, 403, "forbidden", ""),
        # path tricks
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], f"{root}/team-a/../team-b/out"), 400, "bad_uri", "traversal"),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], f"file://{root}/team-a/../team-b"), 400, "bad_uri", "traversal"),
        (
            tok["a"],
            "POST",
            "/v1/jobs",
            label(root, [f"{root}/team-a/../team-b/scenes/s0"], root / "team-a/o"),
            400,
            "bad_uri",
            "",
        ),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], f"{root}/team-a/./out"), 400, "bad_uri", "'.'"),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], "s3://bucket-a/team-a/../x"), 400, "bad_uri", "traversal"),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], "team-a/out"), 400, "bad_uri", "is not an absolute path"),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], root / "team-a/escape/out"), 403, "forbidden", ""),
        (
            tok["a"],
            "POST",
            "/v1/jobs",
            label(root, [a_scene], root / "team-a/out", dataset="../x"),
            422,
            "invalid_request",
            "dataset",
        ),
        (tok["a"], "GET", "/v1/datasets/ds-b/..%2F..%2Fetc", None, 404, "not_found", "not found: GET"),
        # unknown schemes
        (
            tok["a"],
            "POST",
            "/v1/jobs",
            label(root, [a_scene], "gs://bucket/x"),
            400,
            "bad_uri",
            "'gs://bucket/x' is not an absolute path, file:///path or s3",
        ),
        (
            tok["a"],
            "POST",
            "/v1/jobs",
            label(root, ["http://127.0.0.1/scene"], root / "team-a/o"),
            400,
            "bad_uri",
            "inputs.0: 'http://",
        ),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], "ftp:x"), 400, "bad_uri", "config.out: 'ftp:x'"),
        (tok["a"], "POST", "/v1/datasets", {"name": "x", "uri": "s3:/bucket"}, 400, "bad_uri", "uri: 's3:/bucket' is not"),
        (tok["a"], "GET", "/v1/jobs?stat=queued", None, 422, "invalid_request", "stat"),
        # bad bodies
        (tok["a"], "POST", "/v1/jobs", b'{"kind": "label", "inputs": [', 400, "malformed_json", "not valid JSON"),
        (tok["a"], "POST", "/v1/jobs", b"[1, 2]", 422, "invalid_request", ""),
        (tok["a"], "POST", "/v1/jobs", {"kind": "paint", "inputs": ["/x"]}, 422, "invalid_request", "kind"),
        (
            tok["a"],
            "POST",
            "/v1/jobs",
            label(root, [a_scene], root / "team-a/o", batch_size=0),
            422,
            "invalid_request",
            "batch_size",
        ),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], root / "team-a/o", rm_rf=True), 422, "invalid_request", "rm_rf"),
        (
            tok["a"],
            "POST",
            "/v1/jobs",
            label(root, [root / "team-a/nothing"], root / "team-a/o"),
            404,
            "not_found",
            "does not exist",
        ),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], root / "team-a/o", detector="nosuch"), 400, "bad_spec", "nosuch"),
        (
            tok["a"],
            "POST",
            "/v1/jobs",
            label(root, [a_scene], root / "team-a", dataset="ds-b"),
            409,
            "dataset_name_taken",
            "ds-b",
        ),
        (tok["a"], "POST", "/v1/jobs", label(root, [a_scene], root / "team-a/o", detector="x" * 5000), 413, "body_too_large", ""),
    ]
    for token, method, path, body, status, code, words in cases:
        data = body if isinstance(body, bytes) else None
        r = s.api(
            path,
            method,
            token=token,
            body=None if data is not None else body,
            data=data,
            headers={"Content-Type": "application/json"} if data is not None else None,
        )
        assert (r.status, r.error["code"]) == (status, code), (path, body, r.body)
        assert words in r.error["message"], (path, r.error)
        if status == 401:
            assert r.headers.get("www-authenticate") == "Bearer"
    # A chunked body over the limit (no Content-Length to go by) is refused too.
    conn = http.client.HTTPConnection("127.0.0.1", s.port, timeout=30)
    conn.request(
        "POST",
        "/v1/jobs",
        body=iter([b"{" + b" " * 3000, b" " * 3000 + b"}"]),
        encode_chunked=True,
        headers={"Authorization": f"Bearer {tok['a']}", "Content-Type": "application/json"},
    )
    reply = conn.getresponse()
    assert reply.status == 413 and json.loads(reply.read())["error"]["code"] == "body_too_large"
    conn.close()
    # Nothing was written: no job record, no file, no dataset name.
    assert s.api("/v1/jobs", token=tok["admin"]).json()["total"] == jobs_before == 0
    assert tree(root) == before
    assert [d["name"] for d in s.api("/v1/datasets", token=tok["admin"]).json()["datasets"]] == ["ds-b"]


def test_tokens_see_only_their_own_prefixes(guarded):
    s, root, tok = guarded["service"], guarded["root"], guarded["tokens"]
    assert s.api("/v1/datasets", token=tok["a"]).json() == {"datasets": []}
    assert [d["name"] for d in s.api("/v1/datasets", token=tok["b"]).json()["datasets"]] == ["ds-b"]
    me = s.api("/v1/whoami", token=tok["a"]).json()
    assert me["prefixes"] == [{"prefix": f"{root}/team-a/", "write": True}, {"prefix": f"{root}/shared/", "write": False}]
    # B's job is invisible to A (404, not 403: A does not learn it exists), and A cannot cancel it.
    r = s.api(
        "/v1/jobs",
        "POST",
        token=tok["b"],
        body=label(root, [root / "team-b/scenes/s0"], root / "team-b/datasets"),
        headers={"Idempotency-Key": "b-1"},
    )
    assert r.status == 201
    job_id = r.json()["id"]
    assert s.api(f"/v1/jobs/{job_id}", token=tok["a"]).status == 404
    assert s.api(f"/v1/jobs/{job_id}/cancel", "POST", token=tok["a"]).status == 404
    assert s.api(f"/v1/jobs/{job_id}/logs", token=tok["a"]).status == 404
    assert s.api("/v1/jobs", token=tok["a"]).json()["total"] == 0
    assert s.api(f"/v1/jobs/{job_id}", token=tok["b"]).json()["state"] == "queued"
    # The same idempotency key with another request is a conflict, not a second job.
    r = s.api(
        "/v1/jobs",
        "POST",
        token=tok["b"],
        body=label(root, [root / "team-b/scenes/s0"], root / "team-b/other"),
        headers={"Idempotency-Key": "b-1"},
    )
    assert (r.status, r.error["code"]) == (409, "idempotency_conflict") and job_id in r.error["message"]
    assert s.api(f"/v1/jobs/{job_id}/cancel", "POST", token=tok["b"]).json()["state"] == "cancelled"
    # A revoked token is refused from then on.
    extra = s.token(str(root / "team-a"), name="short-lived")
    token_id = s.api("/v1/whoami", token=extra).json()["token_id"]
    r = subprocess.run(
        [*CLI, "token", "revoke", token_id, "--database", s.database],
        capture_output=True,
        text=True,
        env=service_env(s.home),
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert s.api("/v1/whoami", token=extra).status == 401
    # Tokens are stored hashed: the database never holds a secret.
    assert extra.encode() not in (s.home / "service.db").read_bytes()


def test_responses_carry_security_headers(guarded):
    s = guarded["service"]
    for path in ("/dashboard/", "/v1/health", "/v1/jobs"):
        r = s.api(path)
        assert "script-src" not in r.headers["content-security-policy"]  # default-src 'self': no inline or foreign script
        assert r.headers["content-security-policy"].startswith("default-src 'self'")
        assert r.headers["x-content-type-options"] == "nosniff" and r.headers["x-frame-options"] == "DENY"
