"""Whether the process that wrote a progress record is still there.

A long-running writer (a job's driver, a field's trainer) puts :func:`owner` in every progress
record it writes (``{"host", "pid", "heartbeat_at"}``, Unix seconds) and rewrites it at least every
:data:`HEARTBEAT_S` seconds. A reader calls :func:`is_alive`: on the writer's own host the
process id is checked directly; on another host the record counts as alive while its heartbeat is
younger than :data:`STALE_AFTER_S`.
"""

from __future__ import annotations

import os
import socket
import time

#: Seconds between the rewrites of a live writer's record.
HEARTBEAT_S = 10.0
#: A record from another host whose heartbeat is older than this is taken for a dead writer.
STALE_AFTER_S = 120.0


def owner(now: float | None = None) -> dict:
    """This process's identity and the time: ``{"host", "pid", "heartbeat_at"}``."""
    return {"host": socket.gethostname(), "pid": os.getpid(), "heartbeat_at": time.time() if now is None else now}


def pid_alive(pid: int) -> bool:
    """True when a process with id ``pid`` exists on this host (a zombie counts as gone)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            # The state follows the parenthesised command name; Z is a zombie (dead, not yet reaped).
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def is_alive(record: dict | None, now: float | None = None, stale_after: float = STALE_AFTER_S) -> bool:
    """Whether the writer of ``record`` (an :func:`owner` dict) still runs; False for no record."""
    if not isinstance(record, dict):
        return False
    if record.get("host") == socket.gethostname() and isinstance(record.get("pid"), int):
        return pid_alive(record["pid"])
    beat = record.get("heartbeat_at")
    if not isinstance(beat, (int, float)):
        return False
    return (time.time() if now is None else now) - float(beat) <= stale_after
