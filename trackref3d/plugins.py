"""Plugins: installed distributions that add perception backends and trackers.

A plugin is a Python entry point of group ``trackref3d.plugins`` (in its ``pyproject.toml``:
``[project.entry-points."trackref3d.plugins"]`` ``name = "module:callable"``) naming a callable
that takes no arguments and registers what the plugin provides with
:func:`trackref3d.perception.register` and :func:`trackref3d.tracking.register_tracker`.

The registries load the plugins once per process, the first time they are asked for a name they
do not know or for the list of their names, so importing trackref3d runs no plugin. A plugin that
fails to load is left out, and the registries' unknown-name errors name it with its error.
trackref3d's own SynthRef benchmark is one: ``synthref`` registers the ``simulated`` detector
and segmenter and the ``oracle`` tracker.
"""

from __future__ import annotations

import threading
from importlib import metadata

GROUP = "trackref3d.plugins"

_lock = threading.RLock()
_loaded = False
_failures: dict[str, str] = {}


def load_plugins() -> dict[str, str]:
    """Run every plugin's registering callable, once per process (in the order of their names).

    Returns the plugins that failed to load or to register, by name, with the error
    (``"module:callable: ExceptionType: message"``).
    """
    global _loaded
    with _lock:
        if not _loaded:
            # Set first: a plugin asking a registry for its names while it registers must not load the plugins again.
            _loaded = True
            for entry in sorted(metadata.entry_points(group=GROUP), key=lambda e: e.name):
                try:
                    entry.load()()
                except Exception as exc:
                    _failures[entry.name] = f"{entry.value}: {type(exc).__name__}: {exc}"
        return dict(_failures)


def failed_note() -> str:
    """What an unknown-name error adds about plugins that did not load: ``""`` when none failed, else
    ``"; plugin NAME did not load (module:callable: ExceptionType: message)"``, one per plugin."""
    return "".join(f"; plugin {name!r} did not load ({why})" for name, why in sorted(load_plugins().items()))
