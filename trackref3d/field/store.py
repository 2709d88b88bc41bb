"""One least-recently-used store of a predictor's per-text results, bounded in bytes.

A predictor that serves keeps what it computed for a text (its word features, its per-Gaussian
responses, its nearest training text) so that the next view or the next request with that text is
cheap. A service answers an unbounded number of distinct texts, so every such result lives in one
:class:`ResponseStore` whose total size stays within ``max_bytes``: the entries used longest ago
leave first. Sizes are estimated by :func:`nbytes`: a tensor's or array's data, a string's or a
number's Python object, a tuple's items; the key counts as well.

The store imports no torch: tensors are recognised by their ``element_size``/``nelement`` methods.
"""

from __future__ import annotations

import sys
from collections import OrderedDict
from collections.abc import Hashable
from typing import Any

#: Default byte budget of a predictor's store (:class:`~trackref3d.field.predict.FieldPredictor`): about
#: 32,000 texts' responses on a 1,000-Gaussian field, 32 texts' on a million Gaussians.
STORE_BYTES = 2**27
#: Bytes charged per entry on top of its key and value (the LRU's own bookkeeping).
ENTRY_OVERHEAD = 128


def nbytes(value: Any) -> int:
    """Estimated bytes ``value`` holds: the data of tensors and arrays, the objects of strings and
    numbers, the sum over tuples and lists (plus their own object), ``sys.getsizeof`` otherwise."""
    if value is None:
        return 0
    if hasattr(value, "element_size") and hasattr(value, "nelement"):  # a torch tensor
        return int(value.element_size() * value.nelement()) + 80
    if hasattr(value, "nbytes") and hasattr(value, "dtype"):  # a numpy array
        return int(value.nbytes) + 112
    if isinstance(value, (tuple, list)):
        return sys.getsizeof(value) + sum(nbytes(v) for v in value)
    return sys.getsizeof(value)


class ResponseStore:
    """A least-recently-used mapping whose entries total at most ``max_bytes`` (see the module docstring).

    Args:
        max_bytes: the budget (0 keeps nothing). An entry larger than the whole budget is not kept.
    """

    def __init__(self, max_bytes: int = STORE_BYTES) -> None:
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 0:
            raise ValueError(f"max_bytes must be a whole number >= 0, got {max_bytes!r}")
        self.max_bytes = max_bytes
        self._entries: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self._bytes = 0
        self.hits = 0
        self.misses = 0
        self.evictions = 0

    @property
    def nbytes(self) -> int:
        """Bytes the entries hold now (their estimate, :func:`nbytes`), never above ``max_bytes``."""
        return self._bytes

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._entries

    def get(self, key: Hashable, default: Any = None) -> Any:
        """The value under ``key`` (now the most recently used), else ``default``."""
        entry = self._entries.get(key)
        if entry is None:
            self.misses += 1
            return default
        self._entries.move_to_end(key)
        self.hits += 1
        return entry[0]

    def put(self, key: Hashable, value: Any) -> None:
        """Keep ``value`` under ``key`` (replacing what was there), then drop the least recently used
        entries until the total fits ``max_bytes``."""
        self.pop(key)
        size = nbytes(key) + nbytes(value) + ENTRY_OVERHEAD
        if size > self.max_bytes:
            return
        self._entries[key] = (value, size)
        self._bytes += size
        while self._bytes > self.max_bytes:
            _, (_, dropped) = self._entries.popitem(last=False)
            self._bytes -= dropped
            self.evictions += 1

    def pop(self, key: Hashable) -> Any:
        """Remove and return the value under ``key`` (None when there is none)."""
        entry = self._entries.pop(key, None)
        if entry is None:
            return None
        self._bytes -= entry[1]
        return entry[0]

    def clear(self) -> None:
        self._entries.clear()
        self._bytes = 0
