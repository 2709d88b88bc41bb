"""The headless-Chromium helper (tests/browser.py) on a trivial local page: it loads a page from a
127.0.0.1 server, runs its script, and leaves no browser process behind."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from browser import HOST, chromium_browser, require_chromium, stop_process

PAGE = """<!doctype html><html><head><title>pending</title></head>
<body><p id="out">no script</p>
<script>
  document.title = "ready";
  document.getElementById("out").textContent = "sum " + [1, 2, 3, 4].reduce((a, b) => a + b, 0);
</script></body></html>
"""


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind((HOST, 0))
        return int(sock.getsockname()[1])


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if text.encode() in cmdline.read_bytes():
                pids.append(int(cmdline.parent.name))
        except OSError:
            continue
    return pids


def test_chromium_loads_local_page_and_stops(tmp_path):
    require_chromium()
    (tmp_path / "index.html").write_text(PAGE)
    port = _free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "http.server", str(port), "--bind", HOST, "--directory", str(tmp_path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                urllib.request.urlopen(f"http://{HOST}:{port}/", timeout=1)
                break
            except OSError:
                assert server.poll() is None, "http.server exited"
                assert time.monotonic() < deadline, "http.server did not answer"
                time.sleep(0.1)
        with chromium_browser() as browser:
            chromium = browser.chromium
            assert chromium.cdp_url.startswith(f"http://{HOST}:")
            profile = str(chromium.profile)
            assert chromium.pid in _processes_mentioning(profile)
            context = browser.new_context()
            page = context.new_page()
            page.goto(f"http://{HOST}:{port}/index.html")
            assert page.title() == "ready"
            assert page.locator("#out").text_content() == "sum 10"
            context.close()
        assert chromium.proc.poll() is not None, "chromium still running after the context manager exited"
        # the browser's helpers (zygote, renderer, GPU/utility) carry the profile path in their command line
        deadline = time.monotonic() + 10
        while (left := _processes_mentioning(profile)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not left, f"chromium processes left behind: {left}"
    finally:
        stop_process(server)
