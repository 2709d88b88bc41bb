"""Headless Debian Chromium for the browser tests, driven by Playwright over CDP.

``chromium_browser()`` starts ``chromium`` itself (never a Playwright-downloaded browser), on
127.0.0.1 only, with a throwaway profile and Chromium's background networking off, reads the
DevTools port it picked from ``<profile>/DevToolsActivePort``, connects with
``playwright.sync_api``'s ``connect_over_cdp`` and, on exit, closes the connection and stops the
process by its PID (SIGTERM, then SIGKILL after a timeout).

Without ``chromium`` on PATH the test is skipped with the reason, unless ``CI=true``: CI must run
the browser tests, so there it fails.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

HOST = "127.0.0.1"  # DevTools and every page the tests load: loopback only
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0

# Everything that would make Chromium talk to anything but the page under test is off; the host
# resolver answers NOTFOUND for every name except loopback, so a stray request fails fast instead
# of leaving the machine.
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    f"--remote-debugging-address={HOST}",
    "--remote-debugging-port=0",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-domain-reliability",
    "--disable-breakpad",
    "--disable-crash-reporter",
    "--disable-client-side-phishing-detection",
    "--disable-extensions",
    "--disable-component-extensions-with-background-pages",
    "--disable-field-trial-config",
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
    "--disable-backgrounding-occluded-windows",
    "--safebrowsing-disable-auto-update",
    "--no-pings",
    "--no-first-run",
    "--no-default-browser-check",
    "--no-service-autorun",
    "--metrics-recording-only",
    "--password-store=basic",
    "--use-mock-keychain",
    "--no-proxy-server",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1, EXCLUDE localhost",
    "--disable-gpu",
    "--mute-audio",
    "--hide-scrollbars",
    "--disable-features=Translate,OptimizationHints,OptimizationGuideModelDownloading,OptimizationHintsFetching,"
    "OptimizationTargetPrediction,MediaRouter,DialMediaRouteProvider,AutofillServerCommunication,"
    "CertificateTransparencyComponentUpdater,InterestFeedContentSuggestions,PrivacySandboxSettings4,"
    "NetworkTimeServiceQuerying,SafeBrowsing",
]


MISSING = "chromium is not on PATH (Debian: apt-get install chromium); the browser tests need it"


def find_chromium() -> str | None:
    return shutil.which("chromium")


def require_chromium() -> str:
    """The path of ``chromium``; skips the test without it, or fails it when ``CI`` is ``true``."""
    exe = find_chromium()
    if exe is None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"{MISSING}; CI=true, so the browser tests must run", pytrace=False)
        pytest.skip(MISSING)
    return exe


def skip_module_without_chromium() -> None:
    """At a test module's import: skip the whole module without ``chromium`` (before its fixtures cost
    anything), except with ``CI=true``, where its tests run and fail one by one instead."""
    if find_chromium() is None and os.environ.get("CI") != "true":
        pytest.skip(MISSING, allow_module_level=True)


def _log_tail(path: Path, limit: int = 3000) -> str:
    try:
        return path.read_text(errors="replace")[-limit:]
    except OSError as exc:
        return f"(cannot read {path}: {exc})"


def _devtools_port(profile: Path, proc: subprocess.Popen, log_path: Path, timeout: float) -> int:
    """Wait for Chromium to write ``DevToolsActivePort`` (port, then the browser target path)."""
    marker = profile / "DevToolsActivePort"
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise RuntimeError(
                f"chromium exited with code {proc.returncode} before DevTools listened; log:\n{_log_tail(log_path)}"
            )
        try:
            lines = marker.read_text().splitlines()
        except OSError:
            lines = []
        if len(lines) >= 2 and lines[0].strip().isdigit():
            return int(lines[0])
        if time.monotonic() > deadline:
            raise RuntimeError(f"chromium wrote no {marker} within {timeout:.0f} s; log:\n{_log_tail(log_path)}")
        time.sleep(0.05)


def stop_process(proc: subprocess.Popen, timeout: float = STOP_TIMEOUT_S) -> None:
    """SIGTERM the process by its PID, SIGKILL it if it is still there after ``timeout``."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout)


class ChromiumProcess:
    """The started browser: ``pid``, DevTools ``port`` and ``cdp_url``; ``proc`` is the Popen."""

    def __init__(self, proc: subprocess.Popen, port: int, profile: Path, log_path: Path):
        self.proc, self.port, self.profile, self.log_path = proc, port, profile, log_path
        self.pid = proc.pid
        self.cdp_url = f"http://{HOST}:{port}"

    def log_tail(self) -> str:
        return _log_tail(self.log_path)


@contextmanager
def chromium_process(timeout: float = START_TIMEOUT_S) -> Iterator[ChromiumProcess]:
    """Start headless ``chromium`` with a temporary profile; stop it by PID on exit."""
    exe = require_chromium()
    with tempfile.TemporaryDirectory(prefix="trackref3d-chromium-", ignore_cleanup_errors=True) as tmp:
        profile = Path(tmp) / "profile"
        profile.mkdir()
        log_path = Path(tmp) / "chromium.log"
        with open(log_path, "wb") as log:
            # Debian's /usr/bin/chromium is a shell wrapper that execs the browser, so the PID is the browser's.
            proc = subprocess.Popen(
                [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"],
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        try:
            port = _devtools_port(profile, proc, log_path, timeout)
            yield ChromiumProcess(proc, port, profile, log_path)
        finally:
            stop_process(proc)


_playwright = None  # one sync Playwright driver per process: a second sync_playwright() inside the first fails
_playwright_users = 0


@contextmanager
def _shared_playwright() -> Iterator:
    global _playwright, _playwright_users
    from playwright.sync_api import sync_playwright

    if _playwright is None:
        _playwright = sync_playwright().start()
    _playwright_users += 1
    try:
        yield _playwright
    finally:
        _playwright_users -= 1
        if _playwright_users == 0:
            pw, _playwright = _playwright, None
            pw.stop()


@contextmanager
def chromium_browser(timeout: float = START_TIMEOUT_S) -> Iterator:
    """A ``playwright.sync_api.Browser`` connected over CDP to a fresh headless Chromium.

    The browser object gets a ``chromium`` attribute (the ``ChromiumProcess``) for logs and the PID.
    On exit Chromium is asked to quit over CDP (``Browser.close``, so that it reaps its own helper
    processes), then stopped by its PID if it is still there.
    """
    with chromium_process(timeout) as chromium, _shared_playwright() as pw:
        browser = pw.chromium.connect_over_cdp(chromium.cdp_url, timeout=timeout * 1000)
        browser.chromium = chromium
        try:
            yield browser
        finally:
            try:
                browser.new_browser_cdp_session().send("Browser.close")
            except Exception:  # noqa: BLE001 - already gone, or the connection broke: stop_process handles it
                pass
            try:
                browser.close()
            except Exception:  # noqa: BLE001
                pass
            try:
                chromium.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pass  # chromium_process stops it by its PID
