"""TOML text from a document (tomllib's output): top-level ``key = value`` lines, tables and
arrays of tables inline; for tests that write mission and profile files."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

__all__ = ["Raw", "dump", "dump_key", "dump_string", "dump_value"]


@dataclass(frozen=True)
class Raw:
    """TOML text written as it is: deep nesting, dates, dotted keys."""

    text: str


_BARE = re.compile(r"[A-Za-z0-9_-]+")


def dump_string(s: str) -> str:
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def dump_key(k: str) -> str:
    return k if _BARE.fullmatch(k) else dump_string(k)


def dump_value(v) -> str:
    if isinstance(v, Raw):
        return v.text
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return dump_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(dump_value(e) for e in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{dump_key(k)} = {dump_value(e)}" for k, e in v.items()) + "}"
    raise TypeError(type(v))


def dump(doc: dict) -> str:
    """A document as top-level ``key = value`` lines (tables and arrays of tables inline)."""
    return "".join(f"{dump_key(k)} = {dump_value(v)}\n" for k, v in doc.items())
