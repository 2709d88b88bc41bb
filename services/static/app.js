// trackref3d dashboard: plain JS, no build step, no external resources.
// Talks to the job service's /v1 API with `Authorization: Bearer <token>` (token kept in localStorage).
"use strict";

(() => {
  const TOKEN_KEY = "trackref3d.token";
  const POLL_MS = 2000;
  const PAGE_SIZE = 50;
  const LOG_TAIL = 200;
  // queued -> submitted (handed to Ray) -> running -> one of these; any other state counts as still active
  const FINAL = new Set(["succeeded", "failed", "cancelled"]);
  const isActive = (st) => !FINAL.has(st);

  const $ = (sel) => document.querySelector(sel);

  // ---------------------------------------------------------------- DOM helper (no innerHTML with data)
  function h(tag, attrs, ...children) {
    const el = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "class") el.className = v;
      else if (k === "style") el.style.cssText = v;
      else if (k === "dataset") Object.assign(el.dataset, v);
      else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
      else el.setAttribute(k, v === true ? "" : v);
    }
    for (const c of children.flat()) {
      if (c === null || c === undefined || c === false) continue;
      el.append(c instanceof Node ? c : document.createTextNode(String(c)));
    }
    return el;
  }

  // ---------------------------------------------------------------- state
  const state = {
    token: localStorage.getItem(TOKEN_KEY) || "",
    route: { name: "jobs" },
    jobs: { filter: "", offset: 0, total: 0, list: [], selected: null, detailJob: null, timer: null, busy: false },
    scene: null, // the scene JSON
    sceneKey: "",
    viewIndex: 0,
    imageMode: "overlay",
    highlight: null, // track id
    sort: { key: "certainty", dir: 1 }, // the API's certainty_rank: least certain first
    query: null, // last query response
    queryMode: "overlay",
  };

  // ---------------------------------------------------------------- errors
  class ApiError extends Error {
    constructor(status, code, message, where) {
      super(message);
      this.status = status;
      this.code = code;
      this.where = where;
    }
  }

  const errors = new Map(); // source -> text

  function showError(source, err) {
    let text;
    if (err instanceof ApiError) {
      const status = err.status ? `${err.status} ` : "";
      text = `${status}${err.code}: ${err.message}`;
      if (err.where) text += `  (${err.where})`;
    } else {
      text = String(err && err.message ? err.message : err);
    }
    errors.set(source, text);
    renderErrors();
  }

  function clearError(source) {
    if (errors.delete(source)) renderErrors();
  }

  function renderErrors() {
    const banner = $("#error-banner");
    const list = $("#error-list");
    list.replaceChildren(...[...errors.entries()].map(([src, text]) => h("li", {}, h("b", {}, src), " ", text)));
    banner.hidden = errors.size === 0;
  }

  // ---------------------------------------------------------------- API
  function authHeaders() {
    return state.token ? { Authorization: `Bearer ${state.token}` } : {};
  }

  async function apiError(resp, where) {
    let code = `http_${resp.status}`;
    let message = resp.statusText || "request failed";
    const body = await resp.text().catch(() => "");
    try {
      const j = JSON.parse(body);
      if (j && j.error) {
        code = j.error.code || code;
        message = j.error.message || message;
      } else if (j && j.detail) {
        message = typeof j.detail === "string" ? j.detail : JSON.stringify(j.detail);
      }
    } catch {
      if (body) message = body.slice(0, 300);
    }
    return new ApiError(resp.status, code, message, where);
  }

  async function api(method, path, { body, as = "json" } = {}) {
    const where = `${method} ${path}`;
    const headers = { ...authHeaders() };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let resp;
    try {
      resp = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    } catch (e) {
      throw new ApiError(0, "network", `the service did not answer (${e.message})`, where);
    }
    if (!resp.ok) throw await apiError(resp, where);
    if (as === "text") return resp.text();
    if (as === "blob") return resp.blob();
    return resp.json();
  }

  // Images need the bearer header: fetch -> blob -> object URL, revoking the element's previous one.
  const objectUrls = new WeakMap(); // img -> object URL
  const imageSeq = new WeakMap(); // img -> request number (a newer request wins)

  async function loadImage(img, url, source) {
    const seq = (imageSeq.get(img) || 0) + 1;
    imageSeq.set(img, seq);
    img.classList.add("loading");
    try {
      const blob = await api("GET", url, { as: "blob" });
      if (imageSeq.get(img) !== seq) return false;
      setImageSrc(img, URL.createObjectURL(blob), true);
      clearError(source);
      return true;
    } catch (e) {
      if (imageSeq.get(img) !== seq) return false;
      setImageSrc(img, "", false);
      img.classList.add("broken");
      showError(source, e);
      return false;
    } finally {
      if (imageSeq.get(img) === seq) img.classList.remove("loading");
    }
  }

  function setImageSrc(img, src, isObjectUrl) {
    const old = objectUrls.get(img);
    if (old) URL.revokeObjectURL(old);
    if (isObjectUrl) objectUrls.set(img, src);
    else objectUrls.delete(img);
    img.classList.remove("broken");
    if (src) img.src = src;
    else img.removeAttribute("src");
  }

  // Small views (SynthRef is 96x72 or 160x120) are scaled up by a whole factor with pixelated sampling,
  // so masks stay crisp; large ones are fitted to the box. maxHeight caps the displayed height.
  function fitImage(img, maxHeight) {
    const w = img.naturalWidth;
    const hgt = img.naturalHeight;
    const box = img.parentElement;
    if (!w || !hgt || !box) return;
    const avail = box.clientWidth;
    if (!avail) return;
    let scale = Math.min(avail / w, maxHeight / hgt);
    if (scale >= 1) scale = Math.floor(scale);
    img.style.width = `${Math.round(w * scale)}px`;
    img.style.height = `${Math.round(hgt * scale)}px`;
    img.classList.toggle("pixelated", scale >= 2);
  }

  const FIT = [
    ["#scene-overlay", 440],
    ["#query-image", 360],
  ];

  function refit() {
    for (const [sel, maxH] of FIT) fitImage($(sel), maxH);
  }

  function releaseImage(img) {
    imageSeq.set(img, (imageSeq.get(img) || 0) + 1);
    setImageSrc(img, "", false);
  }

  // ---------------------------------------------------------------- formatting
  const pad = (n) => String(n).padStart(2, "0");

  function fmtTime(iso) {
    if (!iso) return "";
    const d = new Date(iso);
    if (Number.isNaN(d.getTime())) return iso;
    return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
  }

  function fmtAgo(iso) {
    if (!iso) return "";
    const s = (Date.now() - new Date(iso).getTime()) / 1000;
    if (!Number.isFinite(s)) return "";
    if (s < 45) return "just now";
    if (s < 3600) return `${Math.round(s / 60)} min ago`;
    if (s < 86400) return `${Math.round(s / 3600)} h ago`;
    return `${Math.round(s / 86400)} d ago`;
  }

  function fmtDuration(startIso, endIso) {
    if (!startIso) return "";
    const end = endIso ? new Date(endIso).getTime() : Date.now();
    let s = Math.max(0, Math.round((end - new Date(startIso).getTime()) / 1000));
    if (!Number.isFinite(s)) return "";
    const hh = Math.floor(s / 3600);
    s -= hh * 3600;
    const mm = Math.floor(s / 60);
    s -= mm * 60;
    return hh ? `${hh}h ${pad(mm)}m` : mm ? `${mm}m ${pad(s)}s` : `${s}s`;
  }

  const pct = (x) => `${(100 * x).toFixed(0)}%`;

  function badge(st) {
    return h("span", { class: `badge badge-${st}`, "data-testid": "state-badge", "data-state": st }, st);
  }

  function bar(done, total, label, st = "") {
    const frac = total > 0 ? Math.min(1, done / total) : 0;
    return h(
      "div",
      { class: "progress", title: `${done} / ${total} ${label}` },
      h("div", { class: "progress-track" }, h("div", { class: `progress-fill${st ? ` fill-${st}` : ""}`, style: `width:${(100 * frac).toFixed(1)}%` })),
      h("span", { class: "progress-text" }, `${done}/${total} ${label}`),
    );
  }

  // ---------------------------------------------------------------- token + whoami
  async function refreshWhoami() {
    const el = $("#whoami");
    if (!state.token) {
      el.dataset.state = "none";
      el.replaceChildren("no token: paste one above to start");
      return false;
    }
    el.dataset.state = "checking";
    el.replaceChildren("checking token…");
    try {
      const me = await api("GET", "/v1/whoami");
      el.dataset.state = "ok";
      const prefixes = me.prefixes || [];
      const writable = prefixes.filter((p) => p.write).length;
      el.replaceChildren(
        h("span", { class: "dot ok" }),
        h("b", { "data-testid": "whoami-name" }, me.name || me.token_id),
        h("span", { class: "muted mono small" }, me.token_id),
        h("span", { class: "chip" }, `${prefixes.length} prefix${prefixes.length === 1 ? "" : "es"} · ${writable} rw`),
      );
      el.title = [`token ${me.token_id} (${me.name})`, ...prefixes.map((p) => `${p.write ? "read/write" : "read only"}  ${p.prefix || "(everything)"}`)].join("\n");
      clearError("token");
      return true;
    } catch (e) {
      el.dataset.state = "error";
      if (e.status === 401) {
        el.replaceChildren(h("span", { class: "dot bad" }), "token not accepted");
        showError("token", new ApiError(401, e.code, `token not accepted (${e.message})`, e.where));
      } else {
        el.replaceChildren(h("span", { class: "dot bad" }), `cannot check the token: ${e.message}`);
        showError("token", e);
      }
      return false;
    }
  }

  // the service's health needs no token: version, Ray, job counts (in the tooltip)
  async function refreshHealth() {
    const el = $("#health");
    try {
      const hl = await api("GET", "/v1/health");
      const ok = hl.status === "ok";
      el.dataset.state = ok ? "ok" : "degraded";
      el.replaceChildren(h("span", { class: `dot ${ok ? "ok" : "warn"}` }), ` ${ok ? "service ok" : `service ${hl.status}`} · v${hl.version}`);
      el.title = JSON.stringify({ ray: hl.ray, jobs: hl.jobs }, null, 1);
      clearError("health");
    } catch (e) {
      el.dataset.state = "down";
      el.replaceChildren(h("span", { class: "dot bad" }), " service unreachable");
      if (e.status !== 401) showError("health", e);
    }
  }

  function setToken(tok) {
    state.token = tok.trim();
    if (state.token) localStorage.setItem(TOKEN_KEY, state.token);
    else localStorage.removeItem(TOKEN_KEY);
    $("#token").value = state.token;
    errors.clear();
    renderErrors();
    refreshWhoami();
    route(true);
  }

  // ---------------------------------------------------------------- jobs
  function jobsQuery() {
    const p = new URLSearchParams({ limit: String(PAGE_SIZE), offset: String(state.jobs.offset) });
    if (state.jobs.filter) p.set("state", state.jobs.filter);
    return `/v1/jobs?${p}`;
  }

  async function pollJobs() {
    const J = state.jobs;
    if (J.busy || state.route.name !== "jobs" || !state.token) return;
    J.busy = true;
    try {
      const res = await api("GET", jobsQuery());
      J.list = res.jobs || [];
      J.total = res.total ?? J.list.length;
      clearError("jobs");
      renderJobs();
      $("#jobs-updated").textContent = `updated ${fmtTime(new Date().toISOString()).slice(11)} · refreshes every 2 s`;
      if (J.selected) await refreshJobDetail();
    } catch (e) {
      showError("jobs", e);
      $("#jobs-updated").textContent = "update failed";
    } finally {
      J.busy = false;
    }
  }

  function startJobsPolling() {
    stopJobsPolling();
    pollJobs();
    state.jobs.timer = setInterval(pollJobs, POLL_MS);
  }

  function stopJobsPolling() {
    if (state.jobs.timer) clearInterval(state.jobs.timer);
    state.jobs.timer = null;
  }

  function cancelButton(job, cls = "btn btn-small btn-danger") {
    if (!isActive(job.state)) return null;
    return h(
      "button",
      {
        type: "button",
        class: cls,
        "data-testid": "job-cancel",
        onclick: async (ev) => {
          ev.stopPropagation();
          ev.currentTarget.disabled = true;
          try {
            await api("POST", `/v1/jobs/${encodeURIComponent(job.id)}/cancel`);
            clearError("cancel");
          } catch (e) {
            showError("cancel", e);
          }
          pollJobs();
        },
      },
      "Cancel",
    );
  }

  function renderJobs() {
    const J = state.jobs;
    const tbody = $("#jobs-table tbody");
    const rows = J.list.map((job) => {
      const p = job.progress || {};
      const showViews = job.kind !== "train" || (p.views_total || 0) > 0; // a train job counts scenes only
      const progress = h(
        "div",
        { class: "progress-stack" },
        showViews ? bar(p.views_done || 0, p.views_total || 0, "views", job.state) : null,
        bar(p.scenes_done || 0, p.scenes_total || 0, "scenes", job.state),
      );
      return h(
        "tr",
        {
          class: `clickable${J.selected === job.id ? " selected" : ""}`,
          "data-testid": "job-row",
          "data-job-id": job.id,
          "data-state": job.state,
          onclick: () => {
            location.hash = `#/jobs/${encodeURIComponent(job.id)}`;
          },
        },
        h("td", { class: "mono nowrap" }, job.id),
        h("td", {}, job.kind),
        h("td", {}, badge(job.state)),
        h("td", { class: "col-progress" }, progress),
        h("td", { class: "nowrap", title: job.created_at }, fmtTime(job.created_at), h("div", { class: "muted small" }, fmtAgo(job.created_at))),
        h("td", { class: "nowrap" }, fmtDuration(job.started_at, job.finished_at)),
        h("td", { class: "error-cell", title: job.error || "" }, job.error || ""),
        h("td", { class: "actions" }, cancelButton(job)),
      );
    });
    tbody.replaceChildren(...rows);
    const empty = $("#jobs-empty");
    empty.hidden = rows.length > 0;
    empty.textContent = J.filter ? `No ${J.filter} jobs.` : "No jobs yet. Submit one with POST /v1/jobs.";
    const first = J.total ? J.offset + 1 : 0;
    const last = J.offset + J.list.length;
    $("#jobs-count").textContent = `${first}–${last} of ${J.total}${J.filter ? ` ${J.filter}` : ""}`;
    $("#jobs-prev").disabled = J.offset === 0;
    $("#jobs-next").disabled = last >= J.total;
  }

  async function refreshJobDetail() {
    const J = state.jobs;
    const id = J.selected;
    if (!id) return;
    const prev = J.detailJob;
    // a finished job does not change: fetch it (and its logs) once
    if (prev && prev.id === id && !isActive(prev.state) && J.detailFinal) return;
    try {
      const job = await api("GET", `/v1/jobs/${encodeURIComponent(id)}`);
      if (J.selected !== id) return;
      J.detailJob = job;
      renderJobDetail(job);
      clearError("job");
      const logs = await api("GET", `/v1/jobs/${encodeURIComponent(id)}/logs?tail=${LOG_TAIL}`, { as: "text" });
      if (J.selected !== id) return;
      const pre = $("#job-logs");
      const atBottom = pre.scrollTop + pre.clientHeight >= pre.scrollHeight - 4;
      pre.textContent = logs || "(no log lines yet)";
      if (atBottom) pre.scrollTop = pre.scrollHeight;
      clearError("logs");
      J.detailFinal = !isActive(job.state);
    } catch (e) {
      showError(e.where && e.where.includes("/logs") ? "logs" : "job", e);
    }
  }

  function kvRows(dl, pairs) {
    dl.replaceChildren(...pairs.filter(([, v]) => v !== null && v !== undefined && v !== "").flatMap(([k, v]) => [h("dt", {}, k), h("dd", {}, v)]));
  }

  function renderJobDetail(job) {
    const panel = $("#job-detail");
    panel.hidden = false;
    panel.dataset.jobId = job.id;
    $("#job-detail-title").replaceChildren(`${job.kind} job `, h("span", { class: "mono" }, job.id));
    $("#job-detail-state").replaceChildren(badge(job.state));
    const cancel = $("#job-detail-cancel");
    cancel.hidden = !isActive(job.state);
    cancel.disabled = false;
    const p = job.progress || {};
    kvRows($("#job-detail-meta"), [
      ["created", `${fmtTime(job.created_at)} (${fmtAgo(job.created_at)})`],
      ["started", fmtTime(job.started_at)],
      ["finished", fmtTime(job.finished_at)],
      ["duration", fmtDuration(job.started_at, job.finished_at)],
      ["progress", `${job.kind !== "train" || p.views_total ? `${p.views_done || 0}/${p.views_total || 0} views, ` : ""}${p.scenes_done || 0}/${p.scenes_total || 0} scenes`],
      ["inputs", (job.inputs || []).length ? h("div", {}, ...(job.inputs || []).map((u) => h("div", { class: "mono" }, u))) : null],
      ["error", job.error ? h("span", { class: "error-text" }, job.error) : null],
    ]);
    const dsName = job.outputs && job.outputs.dataset ? job.outputs.dataset.name : null;
    const scenes = (p.scenes || []).map((s) =>
      h(
        "tr",
        { "data-testid": "job-scene-row" },
        h(
          "td",
          { class: "mono" },
          s.scene_id && dsName && ["published", "trained"].includes(s.status)
            ? h("a", { href: `#/datasets/${encodeURIComponent(dsName)}/${encodeURIComponent(s.scene_id)}`, title: "open in the scene browser" }, s.scene_id)
            : s.scene_id || "—",
        ),
        h("td", { class: "mono small wrap" }, s.uri),
        h(
          "td",
          {},
          // a scene still "running"/"pending" in a job that ended was cut off by it
          !isActive(job.state) && ["running", "pending"].includes(s.status)
            ? h("span", { title: `the job ended (${job.state}) while this scene was ${s.status}` }, badge("stopped"))
            : badge(s.status),
        ),
        h("td", { class: "col-progress" }, s.views || job.kind !== "train" ? bar(s.done || 0, s.views || 0, "views", s.status) : h("span", { class: "muted" }, "—")),
        h("td", { class: "error-cell", title: s.error || "" }, s.error || ""),
      ),
    );
    $("#job-scenes tbody").replaceChildren(...(scenes.length ? scenes : [h("tr", {}, h("td", { colspan: 5, class: "muted" }, "no scenes resolved yet"))]));
    const out = job.outputs || {};
    const ds = out.dataset;
    kvRows($("#job-outputs"), [
      [
        "dataset",
        ds
          ? h("span", {}, h("a", { href: "#/datasets", "data-testid": "job-dataset-link" }, ds.name), " ", h("span", { class: "mono muted small" }, ds.uri || ""))
          : null,
      ],
      ["summary", out.summary_uri ? h("span", { class: "mono" }, out.summary_uri) : null],
      ["fields", out.fields_uri ? h("span", { class: "mono" }, out.fields_uri) : null],
      ["export", out.export_uri ? h("span", { class: "mono" }, out.export_uri) : null],
    ]);
    if (!$("#job-outputs").children.length) $("#job-outputs").replaceChildren(h("dd", { class: "muted" }, isActive(job.state) ? "not yet" : "none"));
    $("#job-config").textContent = JSON.stringify({ inputs: job.inputs, config: job.config }, null, 2);
  }

  function openJob(id) {
    const J = state.jobs;
    if (J.selected !== id) {
      J.selected = id;
      J.detailJob = null;
      J.detailFinal = false;
      $("#job-logs").textContent = "loading…";
      $("#job-detail").hidden = true;
    }
    renderJobs();
    refreshJobDetail().then(() => {
      if (state.jobs.selected === id && !$("#job-detail").hidden) $("#job-detail").scrollIntoView({ block: "nearest" });
    });
  }

  function closeJob() {
    state.jobs.selected = null;
    state.jobs.detailJob = null;
    $("#job-detail").hidden = true;
    renderJobs();
  }

  // ---------------------------------------------------------------- datasets
  async function loadDatasets() {
    if (!state.token) return;
    try {
      const res = await api("GET", "/v1/datasets");
      clearError("datasets");
      const list = res.datasets || [];
      $("#datasets-count").textContent = `${list.length} dataset${list.length === 1 ? "" : "s"}`;
      const rows = list.map((ds) => {
        const fieldScenes = new Set((ds.fields || []).map((f) => f.scene_id));
        // Fields a run is training: shown with the run's step, queryable only once published.
        const training = new Map((ds.training || []).map((t) => [t.scene_id, t]));
        const scenes = (ds.scenes || []).map((sc) => {
          const run = training.get(sc);
          const title = fieldScenes.has(sc) ? "has a trained field (text queries)" : "no trained field";
          return h(
            "a",
            {
              class: "chip chip-link mono",
              href: `#/datasets/${encodeURIComponent(ds.name)}/${encodeURIComponent(sc)}`,
              "data-testid": "scene-link",
              "data-dataset": ds.name,
              "data-scene": sc,
              title: run ? `${title}; a field is training (step ${run.step} of ${run.total_steps})` : title,
            },
            sc,
            fieldScenes.has(sc) ? h("span", { class: "field-mark" }, "field") : null,
            run
              ? h("span", { class: "field-mark training", "data-testid": "field-training" }, `training ${run.step}/${run.total_steps}`)
              : null,
          );
        });
        return h(
          "tr",
          { "data-testid": "dataset-row", "data-dataset": ds.name },
          h("td", {}, h("b", {}, ds.name)),
          h("td", { class: "mono small wrap" }, ds.uri),
          h("td", {}, h("div", { class: "chips" }, ...(scenes.length ? scenes : [h("span", { class: "muted" }, "no scenes")]))),
        );
      });
      $("#datasets-table tbody").replaceChildren(...rows);
      const empty = $("#datasets-empty");
      empty.hidden = rows.length > 0;
      empty.textContent = "No datasets yet: a succeeded label job publishes one.";
    } catch (e) {
      showError("datasets", e);
    }
  }

  // ---------------------------------------------------------------- scene browser
  function withTrack(url, track) {
    const u = new URL(url, location.origin);
    if (track !== null && track !== undefined) u.searchParams.set("track", String(track));
    return u.pathname + u.search;
  }

  async function openScene(dataset, sceneId) {
    const key = `${dataset}/${sceneId}`;
    if (state.sceneKey === key && state.scene) {
      renderScene();
      return;
    }
    state.sceneKey = key;
    state.scene = null;
    state.viewIndex = 0;
    state.highlight = null;
    state.query = null;
    state.sort = { key: "certainty", dir: 1 };
    $("#scene-dataset").textContent = dataset;
    $("#scene-title").textContent = sceneId;
    $("#scene-uri").textContent = "";
    $("#scene-counts").replaceChildren();
    $("#view-strip").replaceChildren();
    $("#tracks-table tbody").replaceChildren();
    $("#query-result").hidden = true;
    $("#query-status").textContent = "";
    for (const img of document.querySelectorAll("#tracks-table img")) releaseImage(img);
    releaseImage($("#scene-overlay"));
    $("#overlay-status").textContent = "loading…";
    if (!state.token) return;
    try {
      const scene = await api("GET", `/v1/datasets/${encodeURIComponent(dataset)}/${encodeURIComponent(sceneId)}`);
      if (state.sceneKey !== key) return;
      state.scene = scene;
      clearError("scene");
      renderScene();
    } catch (e) {
      $("#overlay-status").textContent = "could not load the scene";
      showError("scene", e);
    }
  }

  function renderScene() {
    const sc = state.scene;
    if (!sc) return;
    $("#scene-dataset").textContent = sc.dataset;
    $("#scene-title").textContent = sc.scene_id;
    $("#scene-uri").textContent = sc.uri || "";
    const scalar = (v) => (v !== null && typeof v === "object" ? Object.entries(v).map(([k, x]) => `${k} ${scalar(x)}`).join(", ") : String(v));
    const counts = Object.entries(sc.counts || {}).map(([k, v]) =>
      h("span", { class: "chip", "data-count": k }, h("span", { class: "muted" }, k.replaceAll("_", " ")), " ", scalar(v)),
    );
    const backends = Object.entries(sc.backends || {})
      .filter(([, v]) => v !== null && v !== "" && !(typeof v === "object" && Object.keys(v).length === 0))
      .map(([k, v]) => {
        const text = scalar(v);
        return h("span", { class: "chip chip-backend", title: `${k}: ${text}` }, h("span", { class: "muted" }, k.replaceAll("_", " ")), " ", text.length > 48 ? `${text.slice(0, 47)}…` : text);
      });
    $("#scene-counts").replaceChildren(...counts, ...backends);
    const views = sc.views || [];
    $("#view-strip").replaceChildren(
      ...views.map((v, i) =>
        h(
          "button",
          {
            type: "button",
            class: "view-chip mono",
            role: "option",
            "data-testid": "view-chip",
            "data-view": v.view_id,
            "data-index": String(i),
            title: `${v.width}×${v.height}, ${v.masks} masks`,
            onclick: () => selectView(i),
          },
          v.view_id,
          h("span", { class: "view-masks" }, String(v.masks)),
        ),
      ),
    );
    const hasField = !!sc.field;
    $("#query-panel").hidden = !hasField;
    $("#query-none").hidden = hasField;
    if (hasField) $("#query-field").textContent = `field ${sc.field.id}`;
    renderTracks();
    selectView(Math.min(state.viewIndex, Math.max(0, views.length - 1)));
  }

  function currentView() {
    const views = (state.scene && state.scene.views) || [];
    return views[state.viewIndex] || null;
  }

  function selectView(i) {
    const views = (state.scene && state.scene.views) || [];
    if (!views.length) {
      $("#overlay-status").textContent = "this scene has no views";
      return;
    }
    state.viewIndex = (i + views.length) % views.length;
    const v = views[state.viewIndex];
    for (const chip of document.querySelectorAll("#view-strip .view-chip")) {
      const on = Number(chip.dataset.index) === state.viewIndex;
      chip.classList.toggle("active", on);
      chip.setAttribute("aria-selected", on ? "true" : "false");
      if (on) chip.scrollIntoView({ block: "nearest", inline: "nearest" });
    }
    $("#view-current").textContent = v.view_id;
    $("#view-caption").textContent = `${state.viewIndex + 1} of ${views.length} · ${v.width}×${v.height} · ${v.masks} masks`;
    $("#query-view").textContent = v.view_id;
    loadViewImage();
  }

  async function loadViewImage() {
    const v = currentView();
    if (!v) return;
    const img = $("#scene-overlay");
    const url = state.imageMode === "image" ? v.image_url : withTrack(v.overlay_url, state.highlight);
    img.dataset.view = v.view_id;
    img.dataset.track = state.highlight === null ? "" : String(state.highlight);
    img.dataset.mode = state.imageMode;
    img.dataset.loaded = "false";
    $("#overlay-status").textContent = "";
    const ok = await loadImage(img, url, "image");
    if (ok) {
      await img.decode().catch(() => {});
      img.dataset.loaded = "true";
    } else if (img.dataset.view === v.view_id) {
      $("#overlay-status").textContent = "image failed to load";
    }
    const t = state.highlight !== null ? trackById(state.highlight) : null;
    $("#highlight-note").replaceChildren(
      ...(t
        ? [h("span", { class: "swatch", style: `background:${t.color}` }), ` highlighting track ${t.track_id} (${t.canonical_label})`,
           state.imageMode === "image" ? " — switch to Overlay to see it" : ""]
        : ["Masks are coloured by track and labelled with each track's canonical label."]),
    );
  }

  function setImageMode(mode) {
    state.imageMode = mode;
    $("#show-overlay").classList.toggle("active", mode === "overlay");
    $("#show-image").classList.toggle("active", mode === "image");
    loadViewImage();
  }

  function trackById(id) {
    return ((state.scene && state.scene.tracks) || []).find((t) => t.track_id === id) || null;
  }

  const SORT_LABELS = {
    certainty: "certainty",
    track_id: "track id",
    canonical_label: "label",
    agreement: "agreement",
    histogram: "number of distinct labels",
    n_views: "views",
  };

  function sortValue(t, key) {
    if (key === "histogram") return Object.keys(t.label_histogram || {}).length;
    if (key === "certainty") return t.certainty_rank;
    const v = t[key];
    return typeof v === "string" ? v.toLowerCase() : v ?? -Infinity;
  }

  function sortedTracks() {
    const { key, dir } = state.sort;
    const tracks = [...((state.scene && state.scene.tracks) || [])];
    tracks.sort((a, b) => {
      const x = sortValue(a, key);
      const y = sortValue(b, key);
      if (x < y) return -dir;
      if (x > y) return dir;
      return a.track_id - b.track_id;
    });
    return tracks;
  }

  function sortNote() {
    const { key, dir } = state.sort;
    if (key === "certainty" && dir === 1) {
      return "Least certain tracks first: those seen in too few views (marked in Views) before the rest, then by ascending agreement. Click a column header to re-sort.";
    }
    return `Sorted by ${SORT_LABELS[key]}, ${dir === 1 ? "ascending" : "descending"}. Click a column header to re-sort.`;
  }

  function renderTracks() {
    const sc = state.scene;
    const tracks = sortedTracks();
    $("#tracks-count").textContent = `${tracks.length} track${tracks.length === 1 ? "" : "s"}`;
    const table = $("#tracks-table");
    table.dataset.sortKey = state.sort.key;
    table.dataset.sortDir = state.sort.dir === 1 ? "asc" : "desc";
    for (const th of table.querySelectorAll("th[data-sort]")) {
      const on = th.dataset.sort === state.sort.key;
      th.setAttribute("aria-sort", on ? (state.sort.dir === 1 ? "ascending" : "descending") : "none");
    }
    $("#tracks-sort-note").textContent = sortNote();
    $("#tracks-sort-certain").hidden = state.sort.key === "certainty";
    const oldImgs = [...table.querySelectorAll("tbody img")];
    for (const img of oldImgs) releaseImage(img);
    const rows = tracks.map((t) => {
      const hist = Object.entries(t.label_histogram || {}).sort((a, b) => b[1] - a[1]);
      const total = hist.reduce((s, [, n]) => s + n, 0) || 1;
      const thumb = h("img", { class: "thumb", alt: `keyframe of track ${t.track_id}`, "data-testid": "track-thumb" });
      if (t.thumbnail_url) loadImage(thumb, t.thumbnail_url, "thumbnails");
      const descs = [...(t.descriptions || [])].sort((a, b) => a.length - b.length);
      const agree = Number(t.agreement) || 0;
      return h(
        "tr",
        {
          class: `clickable${state.highlight === t.track_id ? " selected" : ""}`,
          "data-testid": "track-row",
          "data-track-id": String(t.track_id),
          "data-agreement": String(t.agreement),
          "data-n-views": String(t.n_views),
          "data-few-views": String(Boolean(t.few_views)),
          "data-certainty-rank": String(t.certainty_rank),
          onclick: () => highlightTrack(t.track_id),
        },
        h("td", { class: "nowrap" }, h("span", { class: "swatch", style: `background:${t.color}`, title: t.color }), h("span", { class: "mono" }, String(t.track_id))),
        h("td", {}, h("b", {}, t.canonical_label)),
        h(
          "td",
          { class: "col-agree", title: `${(100 * agree).toFixed(1)}% of this track's label votes agree with its canonical label` },
          h("div", { class: "agree" }, h("span", { class: "agree-num" }, pct(agree)), h("div", { class: "agree-track" }, h("div", { class: `agree-fill ${agree < 0.5 ? "low" : agree < 0.8 ? "mid" : "high"}`, style: `width:${(100 * agree).toFixed(1)}%` }))),
        ),
        h(
          "td",
          {},
          h(
            "div",
            { class: "hist" },
            ...hist.map(([label, n]) =>
              h(
                "div",
                { class: `hist-row${label === t.canonical_label ? " canon" : ""}`, title: `${label}: ${n} of ${total} votes` },
                h("span", { class: "hist-label" }, label),
                h("span", { class: "hist-bar" }, h("span", { class: "hist-fill", style: `width:${((100 * n) / total).toFixed(1)}%` })),
                h("span", { class: "hist-n" }, `×${n}`),
              ),
            ),
          ),
        ),
        h("td", { class: "thumb-cell" }, thumb, t.keyframe_view !== null && t.keyframe_view !== undefined ? h("div", { class: "muted small mono" }, `view ${t.keyframe_view}`) : null),
        h(
          "td",
          t.few_views
            ? { class: "num few-views", title: `seen in only ${t.n_views} view${t.n_views === 1 ? "" : "s"}: most such tracks are false detections, whatever their agreement` }
            : { class: "num" },
          String(t.n_views),
        ),
        h(
          "td",
          { class: "descs" },
          ...(descs.length ? descriptionList(descs) : [h("span", { class: "muted" }, "—")]),
        ),
      );
    });
    table.querySelector("tbody").replaceChildren(...(rows.length ? rows : [h("tr", {}, h("td", { colspan: 7, class: "muted" }, sc ? "this scene has no tracks" : ""))]));
  }

  const DESCS_SHOWN = 3;

  function descriptionList(descs) {
    const line = (d, i) => h("div", { class: i === 0 ? "desc desc-short" : "desc" }, d);
    const out = descs.slice(0, DESCS_SHOWN).map(line);
    if (descs.length > DESCS_SHOWN) {
      out.push(
        h(
          "details",
          { class: "desc-more", onclick: (ev) => ev.stopPropagation() },
          h("summary", {}, `${descs.length - DESCS_SHOWN} more`),
          ...descs.slice(DESCS_SHOWN).map((d) => line(d, DESCS_SHOWN)),
        ),
      );
    }
    return out;
  }

  function sortBy(key) {
    if (state.sort.key === key) state.sort.dir = -state.sort.dir;
    else state.sort = { key, dir: key === "agreement" ? 1 : key === "n_views" || key === "histogram" ? -1 : 1 };
    renderTracks();
  }

  function highlightTrack(id) {
    state.highlight = state.highlight === id ? null : id;
    for (const tr of document.querySelectorAll("#tracks-table tbody tr[data-track-id]")) {
      tr.classList.toggle("selected", Number(tr.dataset.trackId) === state.highlight);
    }
    if (state.highlight !== null && state.imageMode !== "overlay") setImageMode("overlay");
    else loadViewImage();
    if (state.highlight !== null) $("#overlay-box").scrollIntoView({ block: "nearest" });
  }

  // ---------------------------------------------------------------- query
  async function runQuery(ev) {
    ev.preventDefault();
    const sc = state.scene;
    const v = currentView();
    const text = $("#query-text").value.trim();
    if (!sc || !sc.field || !v) return;
    if (!text) {
      $("#query-status").textContent = "type what to look for first";
      $("#query-text").focus();
      return;
    }
    const threshold = Number($("#query-threshold").value);
    const btn = $("#query-run");
    btn.disabled = true;
    $("#query-status").textContent = "running…";
    $("#query-result").dataset.state = "running";
    const url = sc.field.query_url || `/v1/fields/${encodeURIComponent(sc.field.id)}/query`;
    try {
      const body = { text, view: v.view_id };
      if (Number.isFinite(threshold)) body.threshold = threshold;
      const t0 = performance.now();
      const res = await api("POST", url, { body });
      state.query = res;
      clearError("query");
      $("#query-status").textContent = `answered in ${((performance.now() - t0) / 1000).toFixed(2)} s`;
      renderQuery();
    } catch (e) {
      $("#query-status").textContent = "the query failed (see the banner above)";
      $("#query-result").dataset.state = "error";
      showError("query", e);
    } finally {
      btn.disabled = false;
    }
  }

  function renderQuery() {
    const q = state.query;
    if (!q) return;
    const box = $("#query-result");
    box.hidden = false;
    box.dataset.state = "done";
    box.dataset.view = q.view;
    $("#query-echo").replaceChildren(h("b", {}, `“${q.text}”`), h("span", { class: "muted" }, ` on view ${q.view} · ${q.width}×${q.height}`));
    const b64 = state.queryMode === "mask" ? q.mask_png : q.overlay_png;
    $("#query-image").src = `data:image/png;base64,${b64}`;
    $("#query-show-overlay").classList.toggle("active", state.queryMode === "overlay");
    $("#query-show-mask").classList.toggle("active", state.queryMode === "mask");
    const s = q.stats || {};
    const fmt = (x, d = 3) => (typeof x === "number" ? x.toFixed(d) : String(x ?? ""));
    $("#query-stats tbody").replaceChildren(
      h("tr", {}, h("th", {}, "max"), h("td", { "data-stat": "max" }, fmt(s.max)), h("th", {}, "mean"), h("td", { "data-stat": "mean" }, fmt(s.mean))),
      h(
        "tr",
        {},
        h("th", {}, "pixels"),
        h("td", { "data-stat": "pixels" }, String(s.pixels ?? "")),
        h("th", {}, "fraction"),
        h("td", { "data-stat": "fraction" }, typeof s.fraction === "number" ? `${(100 * s.fraction).toFixed(2)}%` : ""),
      ),
      h("tr", {}, h("th", {}, "threshold"), h("td", {}, fmt(q.threshold, 2)), h("th", {}, "field"), h("td", { class: "mono" }, q.field)),
    );
  }

  // ---------------------------------------------------------------- routing
  function parseHash() {
    const parts = location.hash.replace(/^#\/?/, "").split("/").filter(Boolean).map(decodeURIComponent);
    if (parts[0] === "datasets" && parts.length >= 3) return { name: "scene", dataset: parts[1], scene: parts.slice(2).join("/") };
    if (parts[0] === "datasets") return { name: "datasets" };
    if (parts[0] === "jobs" && parts[1]) return { name: "jobs", job: parts[1] };
    return { name: "jobs" };
  }

  function route(force = false) {
    const r = parseHash();
    state.route = r;
    $("#jobs-view").hidden = r.name !== "jobs";
    $("#datasets-view").hidden = r.name !== "datasets";
    $("#scene-view").hidden = r.name !== "scene";
    $("#tab-jobs").classList.toggle("active", r.name === "jobs");
    $("#tab-datasets").classList.toggle("active", r.name === "datasets" || r.name === "scene");
    if (r.name === "jobs") {
      if (r.job) openJob(r.job);
      else if (state.jobs.selected) closeJob();
      if (state.token) startJobsPolling();
      else {
        stopJobsPolling();
        $("#jobs-table tbody").replaceChildren();
        $("#jobs-empty").hidden = false;
        $("#jobs-empty").textContent = "Enter an API token above to see the jobs.";
      }
    } else {
      stopJobsPolling();
    }
    if (r.name === "datasets") {
      if (state.token) loadDatasets();
      else {
        $("#datasets-table tbody").replaceChildren();
        $("#datasets-empty").hidden = false;
        $("#datasets-empty").textContent = "Enter an API token above to see the datasets.";
      }
    }
    if (r.name === "scene") {
      if (force) state.sceneKey = "";
      openScene(r.dataset, r.scene);
    }
  }

  // ---------------------------------------------------------------- wiring
  function init() {
    $("#token").value = state.token;
    $("#token-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      setToken($("#token").value);
    });
    $("#token-clear").addEventListener("click", () => setToken(""));
    $("#token-show").addEventListener("click", () => {
      const inp = $("#token");
      inp.type = inp.type === "password" ? "text" : "password";
      $("#token-show").textContent = inp.type === "password" ? "Show" : "Hide";
    });
    $("#error-dismiss").addEventListener("click", () => {
      errors.clear();
      renderErrors();
    });
    $("#jobs-filter").addEventListener("change", (ev) => {
      state.jobs.filter = ev.target.value;
      state.jobs.offset = 0;
      pollJobs();
    });
    $("#jobs-prev").addEventListener("click", () => {
      state.jobs.offset = Math.max(0, state.jobs.offset - PAGE_SIZE);
      pollJobs();
    });
    $("#jobs-next").addEventListener("click", () => {
      state.jobs.offset += PAGE_SIZE;
      pollJobs();
    });
    $("#job-detail-close").addEventListener("click", () => {
      location.hash = "#/jobs";
    });
    $("#job-detail-cancel").addEventListener("click", async (ev) => {
      const id = state.jobs.selected;
      if (!id) return;
      ev.currentTarget.disabled = true;
      try {
        await api("POST", `/v1/jobs/${encodeURIComponent(id)}/cancel`);
        clearError("cancel");
      } catch (e) {
        showError("cancel", e);
      }
      state.jobs.detailFinal = false;
      pollJobs();
    });
    $("#datasets-reload").addEventListener("click", loadDatasets);
    $("#tracks-sort-certain").addEventListener("click", () => {
      state.sort = { key: "certainty", dir: 1 };
      renderTracks();
    });
    for (const th of document.querySelectorAll("#tracks-table th[data-sort]")) {
      th.addEventListener("click", () => sortBy(th.dataset.sort));
      th.tabIndex = 0;
      th.addEventListener("keydown", (ev) => {
        if (ev.key === "Enter" || ev.key === " ") {
          ev.preventDefault();
          sortBy(th.dataset.sort);
        }
      });
    }
    $("#view-prev").addEventListener("click", () => selectView(state.viewIndex - 1));
    $("#view-next").addEventListener("click", () => selectView(state.viewIndex + 1));
    $("#show-overlay").addEventListener("click", () => setImageMode("overlay"));
    $("#show-image").addEventListener("click", () => setImageMode("image"));
    $("#query-form").addEventListener("submit", runQuery);
    $("#query-show-overlay").addEventListener("click", () => {
      state.queryMode = "overlay";
      renderQuery();
    });
    $("#query-show-mask").addEventListener("click", () => {
      state.queryMode = "mask";
      renderQuery();
    });
    document.addEventListener("keydown", (ev) => {
      if (state.route.name !== "scene" || ev.target.closest("input, select, textarea")) return;
      if (ev.key === "ArrowLeft") selectView(state.viewIndex - 1);
      if (ev.key === "ArrowRight") selectView(state.viewIndex + 1);
    });
    window.addEventListener("hashchange", () => route());
    for (const [sel, maxH] of FIT) $(sel).addEventListener("load", (ev) => fitImage(ev.target, maxH));
    window.addEventListener("resize", refit);
    document.addEventListener("visibilitychange", () => {
      if (state.route.name !== "jobs" || !state.token) return;
      if (document.hidden) stopJobsPolling();
      else startJobsPolling();
    });
    refreshHealth();
    setInterval(refreshHealth, 30000);
    refreshWhoami();
    route();
  }

  init();
})();
