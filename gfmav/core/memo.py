"""What was computed from an object, remembered while that object is remembered.

A live loop asks the same questions of the same objects again and again: a propagator for
the hold of its period every tick, each follower of a process for the arrays and the checks
of one shared neighbour state. :class:`IdentityMemo` answers those from a small table keyed
by the object's identity (and a hashable tag: an interval, a receiver's bounds). It holds a
reference to each object it remembers, so an ``id`` is never reused while its entry lives,
and it forgets everything at once when full: what a loop asks again comes back at its next
tick.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any

__all__ = ["IdentityMemo"]


class IdentityMemo:
    """``get(obj, tag, compute)``: ``compute()`` once per ``(obj, tag)``, at most ``size``
    entries (``obj`` by identity, ``tag`` by equality)."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"size must be at least 1, got {size}")
        self.size = int(size)
        self._table: dict[tuple[int, Hashable], tuple[object, Any]] = {}

    def __len__(self) -> int:
        return len(self._table)

    def get(self, obj: object, tag: Hashable, compute: Callable[[], Any]) -> Any:
        key = (id(obj), tag)
        hit = self._table.get(key)
        if hit is not None and hit[0] is obj:
            return hit[1]
        value = compute()
        if len(self._table) >= self.size:
            self._table.clear()
        self._table[key] = (obj, value)
        return value
