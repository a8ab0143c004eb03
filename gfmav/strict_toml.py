"""Reading TOML tables strictly: every key known, every value checked, errors naming file and key.

A mission or profile file is untrusted input. Before anything is allocated from it, the file
is bounded (a regular file of at most :data:`MAX_FILE_BYTES`, UTF-8, nested at most
:data:`MAX_NESTING` levels), every number is range-checked before it is converted (an
integer such as ``10**400`` never reaches ``float()``), every string and array is bounded in
length and every matrix in size. Each kind of check is one helper below; each failure is one
:class:`~gfmav.errors.ConfigError` line ``<file>: <dotted key>: <what it violates>``.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from gfmav.errors import ConfigError

__all__ = [
    "Table", "read_toml", "parse_matrix", "parse_vector", "check_number", "show_value",
    "MAX_FILE_BYTES", "MAX_NESTING", "MAX_MATRIX_SIDE", "MAX_ENTRY", "MAX_STRING", "MAX_ITEMS",
]

MAX_FILE_BYTES = 32 << 20
"""Largest mission or profile file, bytes (32 MiB: a 10,000-follower mission is ~1.5 MiB)."""
MAX_NESTING = 16
"""Deepest nesting of tables and arrays below the top level (a compact matrix needs 4)."""
MAX_MATRIX_SIDE = 64
"""Most rows or columns of a matrix."""
MAX_ENTRY = 1e6
"""Largest magnitude of a matrix or vector entry (model rates, gains, positions in m)."""
MAX_STRING = 256
"""Longest string value unless a key says otherwise, characters."""
MAX_ITEMS = 100_000
"""Most items of an array unless a key says otherwise."""

_MISSING = object()
_BARE_KEY = re.compile(r"[A-Za-z0-9_\-*]{1,64}(?:\[\d+\])*")


# ---------------------------------------------------------------------------- the file

def read_toml(path: Path) -> dict:
    """Parse a TOML file; every failure becomes one ConfigError line naming the file.

    Raises
    ------
    ConfigError
        No such file; not a regular file (a folder, ``/dev/zero``, a pipe); larger than
        :data:`MAX_FILE_BYTES`; not UTF-8; malformed TOML; nested deeper than :data:`MAX_NESTING`.
    """
    path = Path(path)
    text = _decode(_read_bounded(path), path)
    _check_brackets(text, path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: malformed TOML: {e}") from None
    except ValueError as e:  # an integer longer than int()'s digit limit
        raise ConfigError(f"{path}: malformed TOML: {str(e).split(':')[0]}") from None
    except RecursionError:  # only if _check_brackets misjudged a string; never a traceback
        raise ConfigError(f"{path}: arrays or tables nested deeper than {MAX_NESTING} levels") from None
    _check_depth(doc, str(path))
    return doc


def _read_bounded(path: Path) -> bytes:
    """The bytes of a regular file of at most MAX_FILE_BYTES (never blocks on a pipe)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        if stat.S_ISDIR(mode):
            raise ConfigError(f"{path}: is a folder, not a TOML file")
        raise ConfigError(f"{path}: is not a regular file (a device, pipe or socket), not a TOML file")
    with os.fdopen(fd, "rb") as f:
        try:
            data = f.read(MAX_FILE_BYTES + 1)
        except OSError as e:
            raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_FILE_BYTES >> 20} MiB, too large for a mission or profile")
    return data


def _decode(data: bytes, path: Path) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise ConfigError(f"{path}: line {line}: not UTF-8 text (byte 0x{data[e.start]:02x} "
                          f"at offset {e.start})") from None


_SPECIAL = re.compile(r"[\[\]{}=\n#\"']")
_STRINGS = {  # each matches in linear time: the alternatives are disjoint
    '"""': re.compile(r'"""(?:[^"\\]|\\.|"(?!""))*"""', re.S),
    "'''": re.compile(r"'''.*?'''", re.S),
    '"': re.compile(r'"(?:[^"\\\n]|\\.)*"'),
    "'": re.compile(r"'[^'\n]*'"),
}


def _check_brackets(text: str, path: Path) -> None:
    """Refuse arrays and inline tables nested deeper than MAX_NESTING before tomllib (which
    recurses once per level) sees them; the error names the statement's key and line.

    A linear scan that skips strings and comments; it need not validate anything, tomllib does.
    """
    depth, line, header, key, start, i = 0, 1, "", "", 0, 0
    while (m := _SPECIAL.search(text, i)) is not None:
        tok, i = m.group(), m.end()
        if tok == "#":
            i = text.find("\n", i)
            if i < 0:
                return
        elif tok in "\"'":
            delim = tok * 3 if text.startswith(tok * 3, m.start()) else tok
            s = _STRINGS[delim].match(text, m.start())
            if s is None:  # unterminated: tomllib reports it; skip to where it would end
                i = len(text) if len(delim) == 3 else text.find("\n", m.start())
                if i < 0:
                    return
            else:
                i = s.end()
                line += s.group().count("\n")
        elif tok == "\n":
            line += 1
            if depth == 0:
                start = i
        elif tok == "=":
            if depth == 0:
                key = text[max(start, m.start() - 200):m.start()].strip()  # bounded: stays linear
        elif tok in "[{":
            if depth == 0 and tok == "[" and m.start() - start < 16 and not text[start:m.start()].strip():
                header = text[i:i + 200].split("]")[0].split("\n")[0].strip("[ \t")
                key = ""
            depth += 1
            if depth > MAX_NESTING:
                where = ".".join(k for k in (header, key) if k)
                raise ConfigError(f"{path}: {_show_key(where) or 'top level'} (line {line}): arrays or "
                                  f"tables nested deeper than {MAX_NESTING} levels")
        else:
            depth = max(depth - 1, 0)


def _check_depth(doc: dict, file: str) -> None:
    """Refuse a document nested deeper than MAX_NESTING (dotted keys and table headers nest
    without brackets); walks with an explicit stack, so it cannot recurse itself."""
    stack: list[tuple[Any, str, int]] = [(doc, "", 0)]
    while stack:
        value, where, depth = stack.pop()
        if depth > MAX_NESTING:
            raise ConfigError(f"{file}: {_show_key(where)}: arrays or tables nested deeper than "
                              f"{MAX_NESTING} levels")
        if isinstance(value, dict):
            stack.extend((v, f"{where}.{k}" if where else str(k), depth + 1) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((v, f"{where}[{k}]", depth + 1) for k, v in enumerate(value))


# ---------------------------------------------------------------------------- single checks

def _show_key(key: str) -> str:
    """A key as it may appear in a one-line message: bare keys as they are, others quoted
    (so a newline in a quoted key cannot split the line) and cut to 64 characters."""
    parts = []
    for part in key.split("."):
        if _BARE_KEY.fullmatch(part) or not part:
            parts.append(part)
        else:
            parts.append(json.dumps(part[:64]) + ("..." if len(part) > 64 else ""))
    return ".".join(parts)


def show_value(v: Any) -> str:
    """A value as it may appear in a one-line message, at most ~60 characters."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        digits = int(math.log10(abs(v))) + 1 if v else 1
        return str(v) if digits <= 16 else f"an integer of {digits} digits"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, str):
        return repr(v) if len(v) <= 60 else f"{v[:40]!r}... ({len(v)} characters)"
    return _kind(v)


def _kind(v: Any) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean", int: "an integer",
            float: "a float"}.get(type(v), type(v).__name__)


def _interval(gt, ge, lt, le) -> str:
    lo = f"({gt:g}" if gt is not None else f"[{ge:g}" if ge is not None else None
    hi = f"{lt:g})" if lt is not None else f"{le:g}]" if le is not None else None
    if lo and hi:
        return f"in {lo}, {hi}"
    if lo:
        return f"> {gt:g}" if gt is not None else f">= {ge:g}"
    return f"< {lt:g}" if lt is not None else f"<= {le:g}"


def check_number(v: Any, where: str, *, gt: float | None = None, ge: float | None = None,
                 lt: float | None = None, le: float | None = None) -> float:
    """A finite number within the given bounds, as a float. Bounds are compared before the
    conversion, so a huge integer is refused rather than overflowing ``float()``."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"{where}: expected a number, got {_kind(v)}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{where}: must be finite, got {v}")
    ok = ((gt is None or v > gt) and (ge is None or v >= ge) and (lt is None or v < lt)
          and (le is None or v <= le))
    if not ok:
        raise ConfigError(f"{where}: must be {_interval(gt, ge, lt, le)}, got {show_value(v)}")
    if isinstance(v, int) and abs(v) > 1e300:  # unbounded keys still never overflow float()
        raise ConfigError(f"{where}: out of range, got {show_value(v)}")
    return float(v)


def _entries(rows: list[list[Any]], where: str, bound: float, vector: bool = False) -> np.ndarray:
    """A rectangular block of numbers of magnitude <= ``bound``, as a float array; checked
    before conversion, so no integer reaches ``float()`` out of range."""
    for r, row in enumerate(rows):
        for c, e in enumerate(row):
            at = f"[{c}]" if vector else f"[{r}][{c}]"
            if isinstance(e, bool) or not isinstance(e, int | float):
                raise ConfigError(f"{where}: expected numbers only, got {_kind(e)} at {at}")
            if isinstance(e, float) and not math.isfinite(e):
                raise ConfigError(f"{where}: non-finite number {e} at {at}")
            if not -bound <= e <= bound:
                raise ConfigError(f"{where}: entries must be within ±{bound:g}, got {show_value(e)} at {at}")
    return np.array(rows, dtype=float).reshape(len(rows), -1)


def _side(n: Any, where: str, what: str, lo: int = 1) -> int:
    """A matrix dimension: an integer in [lo, MAX_MATRIX_SIDE]."""
    if isinstance(n, bool) or not isinstance(n, int) or not lo <= n <= MAX_MATRIX_SIDE:
        raise ConfigError(f"{where}: {what} must be an integer in [{lo}, {MAX_MATRIX_SIDE}], got {show_value(n)}")
    return n


def _length(v: list, where: str, max_len: int, what: str = "items") -> list:
    if len(v) > max_len:
        raise ConfigError(f"{where}: at most {max_len} {what}, got {len(v)}")
    return v


def _definite(a: np.ndarray, where: str, definite: str) -> np.ndarray:
    """``a`` symmetric and positive definite (``"positive"``) or semidefinite (``"semidefinite"``)."""
    if a.shape[0] != a.shape[1]:
        raise ConfigError(f"{where}: must be square, got {a.shape[0]}x{a.shape[1]}")
    scale = max(1.0, float(np.abs(a).max()))
    if np.abs(a - a.T).max() > 1e-9 * scale:
        raise ConfigError(f"{where}: must be symmetric")
    ev = float(np.linalg.eigvalsh(a).min())
    if definite == "positive" and not ev > 1e-12 * scale:
        raise ConfigError(f"{where}: must be positive definite, smallest eigenvalue {ev:.3g}")
    if definite == "semidefinite" and not ev >= -1e-9 * scale:
        raise ConfigError(f"{where}: must be positive semidefinite, smallest eigenvalue {ev:.3g}")
    return a


# ---------------------------------------------------------------------------- tables

class Table:
    """A TOML table read key by key; :meth:`done` refuses keys nobody asked for.

    Parameters
    ----------
    data : dict
        The parsed table.
    file : str
        File name, for error messages.
    where : str
        Dotted key path of this table inside the file ("" for the top level).
    """

    def __init__(self, data: Any, file: str, where: str = ""):
        if not isinstance(data, dict):
            raise ConfigError(f"{file}: {_show_key(where) or 'top level'}: expected a table, got {_kind(data)}")
        self.data = data
        self.file = file
        self.where = where
        self._seen: set[str] = set()

    def key(self, name: str) -> str:
        """Dotted path of ``name`` in the file."""
        return f"{self.where}.{name}" if self.where else name

    def at(self, name: str) -> str:
        """``<file>: <dotted key>``, the start of every message about ``name``."""
        return f"{self.file}: {_show_key(self.key(name))}"

    def error(self, name: str, message: str) -> ConfigError:
        """A ConfigError naming the file and key."""
        return ConfigError(f"{self.at(name)}: {message}")

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        self._seen.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise self.error(name, "missing")
            return default
        return self.data[name]

    def str(self, name: str, default: Any = _MISSING, choices: tuple[str, ...] | None = None,
            max_len: int = MAX_STRING) -> str:
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, str):
            raise self.error(name, f"expected a string, got {_kind(v)}")
        if choices is not None and v not in choices:
            raise self.error(name, f"{show_value(v)} is not one of {', '.join(choices)}")
        if len(v) > max_len:
            raise self.error(name, f"at most {max_len} characters, got {len(v)}")
        return v

    def float(self, name: str, default: Any = _MISSING, *, gt: float | None = None, ge: float | None = None,
              lt: float | None = None, le: float | None = None) -> float:
        """A finite number in the range the bounds give (the message states the range)."""
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        return check_number(v, self.at(name), gt=gt, ge=ge, lt=lt, le=le)

    def int(self, name: str, default: Any = _MISSING, *, ge: int | None = None, le: int | None = None) -> int:
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(name, f"expected an integer, got {_kind(v)}")
        check_number(v, self.at(name), ge=ge, le=le)
        return v

    def bool(self, name: str, default: Any = _MISSING) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise self.error(name, f"expected true or false, got {_kind(v)}")
        return v

    def list(self, name: str, default: Any = _MISSING, *, max_len: int = MAX_ITEMS) -> list:
        """An array of at most ``max_len`` items (of any type: the caller checks them)."""
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, list):
            raise self.error(name, f"expected an array, got {_kind(v)}")
        return _length(v, self.at(name), max_len)

    def table(self, name: str, default: Any = _MISSING) -> Table | None:
        v = self.raw(name, default)
        if v is None:
            return None
        if v is default and default is not _MISSING and not isinstance(v, dict):
            return v
        if not isinstance(v, dict):
            raise self.error(name, f"expected a table, got {_kind(v)}")
        return Table(v, self.file, self.key(name))

    def tables(self, name: str, default: Any = _MISSING, *, max_len: int = MAX_ITEMS) -> list[Table]:
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, list) or not all(isinstance(e, dict) for e in v):
            raise self.error(name, f"expected an array of tables ([[{name}]]), got {_kind(v)}")
        _length(v, self.at(name), max_len, "tables")
        return [Table(e, self.file, f"{self.key(name)}[{k}]") for k, e in enumerate(v)]

    def matrix(self, name: str, default: Any = _MISSING, shape: tuple[int, int] | None = None,
               definite: str | None = None):
        """A matrix (see :func:`parse_matrix`); ``definite`` = ``"positive"`` or ``"semidefinite"``
        also requires it symmetric positive (semi)definite."""
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        a = parse_matrix(v, self.at(name), shape)
        return a if definite is None else _definite(a, self.at(name), definite)

    def vector(self, name: str, default: Any = _MISSING, length: int | None = None):
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        return parse_vector(v, self.at(name), length)

    def done(self) -> None:
        """Refuse any key that was not read."""
        unknown = sorted(set(self.data) - self._seen)
        if unknown:
            more = [_show_key(k) for k in unknown[1:6]] + (["..."] if len(unknown) > 6 else [])
            raise self.error(unknown[0], "unknown key" + (f" (also: {', '.join(more)})" if more else ""))


# ---------------------------------------------------------------------------- arrays

def parse_vector(value: Any, where: str, length: int | None = None) -> np.ndarray:
    """A list of at most :data:`MAX_MATRIX_SIDE` numbers of magnitude <= :data:`MAX_ENTRY`."""
    if not isinstance(value, list):
        raise ConfigError(f"{where}: expected an array of numbers, got {_kind(value)}")
    _length(value, where, MAX_MATRIX_SIDE, "numbers")
    a = _entries([value], where, MAX_ENTRY, vector=True)[0] if value else np.zeros(0)
    if length is not None and a.shape != (length,):
        raise ConfigError(f"{where}: expected {length} numbers, got {a.shape[0]}")
    return a


def parse_matrix(value: Any, where: str, shape: tuple[int, int] | None = None, _depth: int = 0) -> np.ndarray:
    """A matrix written in full or compactly, at most :data:`MAX_MATRIX_SIDE` per side.

    Accepted forms: ``[[a, b], [c, d]]`` (rows); ``{ kron_eye = k, block = [[..]] }`` for
    ``I_k ⊗ block`` (the paper's ``I_2 ⊗ [..]``); ``{ eye = n }`` (optionally ``scale = s``);
    ``{ diag = [..] }``; ``{ zeros = [rows, cols] }``. Sizes are checked before anything is
    allocated; entries are finite and of magnitude <= :data:`MAX_ENTRY`.
    """
    if _depth > MAX_NESTING:
        raise ConfigError(f"{where}: blocks nested deeper than {MAX_NESTING} levels")
    if isinstance(value, dict):
        keys = set(value)
        if keys == {"kron_eye", "block"}:
            k = _side(value["kron_eye"], where, "kron_eye")
            block = parse_matrix(value["block"], where + ".block", None, _depth + 1)
            if k * max(block.shape) > MAX_MATRIX_SIDE:
                raise ConfigError(f"{where}: kron_eye {k} of a {block.shape[0]}x{block.shape[1]} block exceeds "
                                  f"{MAX_MATRIX_SIDE} rows or columns")
            a = np.kron(np.eye(k), block)
        elif keys in ({"eye"}, {"eye", "scale"}):
            n = _side(value["eye"], where, "eye")
            s = check_number(value.get("scale", 1.0), where + ".scale", ge=-MAX_ENTRY, le=MAX_ENTRY)
            a = s * np.eye(n)
        elif keys == {"diag"}:
            a = np.diag(parse_vector(value["diag"], where + ".diag"))
        elif keys == {"zeros"}:
            rc = value["zeros"]
            if not isinstance(rc, list) or len(rc) != 2:
                raise ConfigError(f"{where}: zeros must be [rows, cols]")
            a = np.zeros((_side(rc[0], where, "rows", 0), _side(rc[1], where, "cols", 0)))
        else:
            raise ConfigError(
                f"{where}: a compact matrix is {{kron_eye, block}}, {{eye[, scale]}}, {{diag}} or "
                f"{{zeros}}, got keys {', '.join(_show_key(str(k)) for k in sorted(keys)[:6]) or 'none'}")
    elif isinstance(value, list) and value and all(isinstance(r, list) for r in value):
        _length(value, where, MAX_MATRIX_SIDE, "rows")
        widths = {len(r) for r in value}
        if len(widths) != 1 or 0 in widths:
            raise ConfigError(f"{where}: rows of a matrix must all have the same, non-zero length")
        _length(value[0], where, MAX_MATRIX_SIDE, "columns")
        a = _entries(value, where, MAX_ENTRY)
    else:
        raise ConfigError(f"{where}: expected a matrix ([[..], [..]] or a compact table), got {_kind(value)}")
    if shape is not None and a.shape != shape:
        raise ConfigError(f"{where}: expected shape {shape[0]}x{shape[1]}, got {a.shape[0]}x{a.shape[1]}")
    return a
