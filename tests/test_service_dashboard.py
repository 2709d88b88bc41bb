"""The web dashboard (services/static) in headless Chromium against the real job service.

A browser loads ``/`` (redirected to ``/dashboard/``), enters a token, sees the job list with the
finished jobs and a job's detail and logs, opens a scene (overlay image, tracks table sorted least
certain first in the API's ``certainty_rank`` order, re-sorted by header clicks and back, a track
highlighted), and runs a referring query
on a view. What the page shows is checked against what the API itself answers. Screenshots go to
``test-artifacts/dashboard/`` (01-jobs.png, 02-scene.png, 03-query.png).
"""

from __future__ import annotations

import urllib.parse
from pathlib import Path

import pytest
from browser import chromium_browser, skip_module_without_chromium

# labelled_service comes from conftest.py (tests/service_fixtures.py). Importing it here as well would make
# a second session fixture of this module's own: the service would be labelled and trained twice per run.

# without chromium, skip before the session-scoped labelled_service spends minutes labelling and training
skip_module_without_chromium()

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts" / "dashboard"
VIEWPORT = {"width": 1440, "height": 1000}
TIMEOUT_MS = 15_000
QUERY_TIMEOUT_MS = 60_000  # the first query loads the field and the text encoder


def _api(svc, path: str):
    """GET ``path`` as the page's token, through the tests' shared client; it must answer 200."""
    r = svc.service.api(path, token=svc.token, timeout=120)
    assert r.status == 200, (path, r.body)
    return r


@pytest.fixture(scope="session")  # session, like labelled_service, and requested before it: a missing chromium fails first
def browser():
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with chromium_browser() as b:
        yield b


class PageWatch:
    """What a page did that it should not: uncaught script errors, requests that leave the service."""

    def __init__(self, page, origin: str):
        self.origin = origin
        self.page_errors: list[str] = []
        self.console_errors: list[str] = []
        self.foreign: list[str] = []
        page.on("pageerror", lambda exc: self.page_errors.append(str(exc)))
        page.on("console", self._console)
        page.on("request", self._request)

    def _console(self, msg):
        if msg.type == "error":
            self.console_errors.append(msg.text)

    def _request(self, request):
        url = request.url
        if not (url.startswith(self.origin + "/") or url.startswith(("data:", "blob:"))):
            self.foreign.append(url)

    def check(self, allow_console: tuple[str, ...] = ()):
        assert not self.page_errors, f"script errors on the page: {self.page_errors}"
        assert not self.foreign, f"the dashboard requested something outside the service (must work offline): {self.foreign}"
        unexpected = [m for m in self.console_errors if not any(a in m for a in allow_console)]
        assert not unexpected, f"console errors: {unexpected}"


@pytest.fixture
def page(browser, labelled_service):
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(TIMEOUT_MS)
    pg = context.new_page()
    pg.watch = PageWatch(pg, labelled_service.url)
    try:
        yield pg
    finally:
        context.close()


def _screenshot(page, name: str):
    page.evaluate("window.scrollTo(0, 0)")  # the sticky top bar stays at the top of a full-page shot
    page.screenshot(path=str(ARTIFACTS / name), full_page=True)


def _enter_token(page, token: str):
    page.fill("#token", token)
    page.click("#token-save")


def test_token_and_jobs(page, labelled_service):
    svc = labelled_service
    page.goto(svc.url + "/")
    assert page.url.rstrip("/").endswith("/dashboard") or "/dashboard/" in page.url, page.url

    # a wrong token is refused visibly: the whoami box and the error banner say so
    _enter_token(page, svc.token + "-wrong")
    page.wait_for_selector("#whoami[data-state=error]")
    assert "token not accepted" in page.text_content("#whoami")
    page.wait_for_selector("#error-banner:not([hidden])")
    assert "401" in page.text_content("#error-banner")

    # the right one: who am I, the jobs, no error left
    _enter_token(page, svc.token)
    page.wait_for_selector("#whoami[data-state=ok]")
    me = _api(svc, "/v1/whoami").json()
    assert me["name"] in page.text_content("#whoami")
    assert page.evaluate("localStorage.getItem('trackref3d.token')") == svc.token
    assert page.is_hidden("#error-banner")

    listed = _api(svc, "/v1/jobs?limit=50").json()
    assert listed["jobs"], "the fixture's service has no jobs"
    page.wait_for_selector("#jobs-table tbody tr[data-testid=job-row]")
    page.wait_for_function(
        "n => document.querySelectorAll('#jobs-table tbody tr[data-testid=job-row]').length === n", arg=len(listed["jobs"])
    )
    rows = page.eval_on_selector_all(
        "#jobs-table tbody tr[data-testid=job-row]", "rs => rs.map(r => ({id: r.dataset.jobId, state: r.dataset.state}))"
    )
    assert [r["id"] for r in rows] == [j["id"] for j in listed["jobs"]], "the table is not the API's list, newest first"
    finished = [j for j in listed["jobs"] if j["state"] == "succeeded"]
    assert finished, "expected finished jobs in the fixture"
    job = next((j for j in finished if j["kind"] == "label"), finished[0])  # a label job has views and a dataset
    row = page.locator(f"#jobs-table tr[data-job-id='{job['id']}']")
    assert row.locator("[data-testid=state-badge]").text_content() == "succeeded"
    p = job["progress"]
    assert f"{p['scenes_done']}/{p['scenes_total']} scenes" in row.text_content()
    if job["kind"] == "label":  # a train job counts scenes, not views
        assert f"{p['views_done']}/{p['views_total']} views" in row.text_content()
    assert row.locator("[data-testid=job-cancel]").count() == 0, "a finished job offers no cancel button"

    # the state filter asks the API for that state only
    page.select_option("#jobs-filter", "succeeded")
    page.wait_for_function(
        "() => [...document.querySelectorAll('#jobs-table tbody tr[data-testid=job-row]')].every(r => r.dataset.state === 'succeeded')"
    )
    n_succeeded = _api(svc, "/v1/jobs?state=succeeded&limit=50").json()["total"]
    page.wait_for_function(
        "n => document.querySelectorAll('#jobs-table tbody tr[data-testid=job-row]').length === n", arg=min(n_succeeded, 50)
    )

    page.select_option("#jobs-filter", "")  # back to every state
    page.wait_for_function(
        "n => document.querySelectorAll('#jobs-table tbody tr[data-testid=job-row]').length === n", arg=len(listed["jobs"])
    )

    # a job's detail: per-scene progress, outputs, logs
    row.click()
    page.wait_for_selector(f"#job-detail:not([hidden])[data-job-id='{job['id']}']")
    assert page.locator("#job-scenes tbody tr[data-testid=job-scene-row]").count() == len(p["scenes"])
    logs = _api(svc, f"/v1/jobs/{urllib.parse.quote(job['id'])}/logs?tail=200").body
    page.wait_for_function("() => !['', 'loading…'].includes(document.querySelector('#job-logs').textContent)")
    shown = page.text_content("#job-logs")
    last_line = logs.decode().strip().splitlines()[-1] if logs.strip() else "(no log lines yet)"
    assert last_line.strip() in shown
    if job["outputs"]["dataset"]:
        assert job["outputs"]["dataset"]["name"] in page.text_content("#job-outputs")
    _screenshot(page, "01-jobs.png")
    page.watch.check(allow_console=("401",))  # the wrong token's requests


def _overlay_fingerprint(page) -> list[int]:
    """A coarse 8x8 RGB thumbnail of the shown overlay (object URLs are same-origin: the canvas is readable)."""
    return page.evaluate(
        """() => {
        const img = document.querySelector('#scene-overlay');
        const c = document.createElement('canvas'); c.width = 8; c.height = 8;
        const g = c.getContext('2d'); g.drawImage(img, 0, 0, 8, 8);
        return Array.from(g.getImageData(0, 0, 8, 8).data);
    }"""
    )


def _track_order(page) -> list[dict]:
    return page.eval_on_selector_all(
        "#tracks-table tbody tr[data-testid=track-row]",
        "rs => rs.map(r => ({id: Number(r.dataset.trackId), agreement: Number(r.dataset.agreement), "
        "few: r.dataset.fewViews === 'true'}))",
    )


def test_scene_browser_and_query(page, labelled_service):
    svc = labelled_service
    scene = _api(svc, f"/v1/datasets/{urllib.parse.quote(svc.dataset)}/{urllib.parse.quote(svc.scene)}").json()
    assert scene["tracks"] and scene["views"], "the fixture's scene has no tracks or views"
    page.goto(svc.url + "/dashboard/")
    _enter_token(page, svc.token)
    page.wait_for_selector("#whoami[data-state=ok]")

    # datasets -> the scene
    page.click("#tab-datasets")
    link = page.locator(f"a[data-testid=scene-link][data-dataset='{svc.dataset}'][data-scene='{svc.scene}']")
    link.click()
    page.wait_for_selector("#scene-view:not([hidden])")
    page.wait_for_selector("#tracks-table tbody tr[data-testid=track-row]")

    # the tracks table: every track, least certain first, and the UI says so
    order = _track_order(page)
    assert len(order) == len(scene["tracks"])
    assert sorted(t["id"] for t in order) == sorted(t["track_id"] for t in scene["tracks"])
    by_id = {t["track_id"]: t for t in scene["tracks"]}
    served = sorted(scene["tracks"], key=lambda t: t["certainty_rank"])
    assert [t["id"] for t in order] == [t["track_id"] for t in served], "default sort is not the API's certainty order"
    assert [t["few"] for t in order] == [t["few_views"] for t in served]
    assert page.get_attribute("#tracks-table th[data-sort=agreement]", "aria-sort") == "none"
    assert "least certain" in page.text_content("#tracks-sort-note").lower()
    assert page.locator("#tracks-sort-certain").is_hidden()
    first = page.locator("#tracks-table tbody tr[data-testid=track-row]").first
    t0 = by_id[order[0]["id"]]
    assert t0["canonical_label"] in first.text_content()
    assert f"{100 * t0['agreement']:.0f}%" in first.text_content()
    for label, n in t0["label_histogram"].items():
        assert label in first.text_content() and f"×{n}" in first.text_content()
    with_thumbs = [t for t in scene["tracks"] if t["thumbnail_url"]]
    if with_thumbs:
        page.wait_for_function(
            "n => [...document.querySelectorAll('#tracks-table img[data-testid=track-thumb]')].filter(i => i.complete && i.naturalWidth > 0).length === n",
            arg=len(with_thumbs),
        )

    # the overlay of the chosen view, at the view's size
    view = next(v for v in scene["views"] if v["view_id"] == svc.view)
    page.click(f"#view-strip [data-testid=view-chip][data-view='{svc.view}']")
    page.wait_for_selector(f"#scene-overlay[data-view='{svc.view}'][data-loaded=true][data-track='']")
    size = page.eval_on_selector("#scene-overlay", "i => [i.naturalWidth, i.naturalHeight]")
    assert size == [view["width"], view["height"]]
    assert page.get_attribute("#scene-overlay", "src").startswith("blob:")
    plain = _overlay_fingerprint(page)

    # re-sort by header clicks: agreement ascending, descending, then views
    page.click("#tracks-table th[data-sort=agreement]")
    agreements = [t["agreement"] for t in _track_order(page)]
    assert agreements == sorted(agreements)
    assert page.get_attribute("#tracks-table th[data-sort=agreement]", "aria-sort") == "ascending"
    page.click("#tracks-table th[data-sort=agreement]")
    agreements = [t["agreement"] for t in _track_order(page)]
    assert agreements == sorted(agreements, reverse=True)
    assert page.get_attribute("#tracks-table th[data-sort=agreement]", "aria-sort") == "descending"
    page.click("#tracks-table th[data-sort=n_views]")
    n_views = [by_id[t["id"]]["n_views"] for t in _track_order(page)]
    assert n_views == sorted(n_views, reverse=True)
    page.click("#tracks-sort-certain")  # back to least certain first
    assert [t["id"] for t in _track_order(page)] == [t["track_id"] for t in served]
    assert "least certain" in page.text_content("#tracks-sort-note").lower()

    # a track row highlights that track in the overlay (?track=ID)
    visible = {t["track_id"] for t in scene["tracks"]}
    target = next(t for t in _track_order(page) if t["id"] in visible)["id"]
    page.click(f"#tracks-table tr[data-track-id='{target}']")
    page.wait_for_selector(f"#scene-overlay[data-track='{target}'][data-loaded=true]")
    assert page.locator(f"#tracks-table tr[data-track-id='{target}']").get_attribute("class").split().count("selected") == 1
    assert _overlay_fingerprint(page) != plain, "highlighting a track did not change the overlay"
    _screenshot(page, "02-scene.png")

    # the referring query on the chosen view
    assert scene["field"] and scene["field"]["id"] == svc.field_id
    page.wait_for_selector("#query-panel:not([hidden])")
    assert page.text_content("#query-view") == svc.view
    text = f"the {t0['canonical_label']}"
    page.fill("#query-text", text)
    query_path = f"/v1/fields/{svc.field_id}/query"

    def is_query(r) -> bool:
        return r.request.method == "POST" and urllib.parse.unquote(urllib.parse.urlsplit(r.url).path) == query_path

    with page.expect_response(is_query, timeout=QUERY_TIMEOUT_MS) as answer:
        page.click("#query-run")
    assert answer.value.ok, f"the query failed: {answer.value.status} {answer.value.text()}"
    assert answer.value.request.post_data_json == {"text": text, "view": svc.view, "threshold": 0.5}
    expected = answer.value.json()  # the service's own answer, which the page must show
    assert expected["view"] == svc.view and expected["field"] == svc.field_id
    page.wait_for_selector("#query-result[data-state=done]")
    page.wait_for_function("() => { const i = document.querySelector('#query-image'); return i.complete && i.naturalWidth > 0; }")
    assert page.eval_on_selector("#query-image", "i => [i.naturalWidth, i.naturalHeight]") == [
        expected["width"],
        expected["height"],
    ]
    assert page.text_content("#query-stats [data-stat=pixels]") == str(expected["stats"]["pixels"])
    assert page.text_content("#query-stats [data-stat=max]") == f"{expected['stats']['max']:.3f}"
    assert text in page.text_content("#query-echo")
    _screenshot(page, "03-query.png")
    page.watch.check()
