"""Reading TOML tables strictly: every key known, every value checked, errors naming file and key."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from gfmav.errors import ConfigError

__all__ = ["Table", "read_toml", "parse_matrix", "parse_vector"]

_MISSING = object()


def read_toml(path: Path) -> dict:
    """Parse a TOML file; a syntax error becomes one ConfigError line with the file and position."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: malformed TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None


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
            raise ConfigError(f"{file}: {where or 'top level'}: expected a table, got {_kind(data)}")
        self.data = data
        self.file = file
        self.where = where
        self._seen: set[str] = set()

    def key(self, name: str) -> str:
        """Dotted path of ``name`` in the file."""
        return f"{self.where}.{name}" if self.where else name

    def error(self, name: str, message: str) -> ConfigError:
        """A ConfigError naming the file and key."""
        return ConfigError(f"{self.file}: {self.key(name)}: {message}")

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        self._seen.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise self.error(name, "missing")
            return default
        return self.data[name]

    def str(self, name: str, default: Any = _MISSING, choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, str):
            raise self.error(name, f"expected a string, got {_kind(v)}")
        if choices is not None and v not in choices:
            raise self.error(name, f"{v!r} is not one of {', '.join(choices)}")
        return v

    def float(
        self,
        name: str,
        default: Any = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
    ) -> float:
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.error(name, f"expected a number, got {_kind(v)}")
        v = float(v)
        if not math.isfinite(v):
            raise self.error(name, f"must be finite, got {v}")
        if gt is not None and not v > gt:
            raise self.error(name, f"must be > {gt:g}, got {v:g}")
        if ge is not None and not v >= ge:
            raise self.error(name, f"must be >= {ge:g}, got {v:g}")
        return v

    def int(self, name: str, default: Any = _MISSING, *, ge: int | None = None) -> int:
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(name, f"expected an integer, got {_kind(v)}")
        if ge is not None and v < ge:
            raise self.error(name, f"must be >= {ge}, got {v}")
        return v

    def bool(self, name: str, default: Any = _MISSING) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise self.error(name, f"expected true or false, got {_kind(v)}")
        return v

    def table(self, name: str, default: Any = _MISSING) -> Table | None:
        v = self.raw(name, default)
        if v is None:
            return None
        if v is default and default is not _MISSING and not isinstance(v, dict):
            return v
        if not isinstance(v, dict):
            raise self.error(name, f"expected a table, got {_kind(v)}")
        return Table(v, self.file, self.key(name))

    def tables(self, name: str, default: Any = _MISSING) -> list[Table]:
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, list) or not all(isinstance(e, dict) for e in v):
            raise self.error(name, f"expected an array of tables ([[{name}]]), got {_kind(v)}")
        return [Table(e, self.file, f"{self.key(name)}[{k}]") for k, e in enumerate(v)]

    def matrix(self, name: str, default: Any = _MISSING, shape: tuple[int, int] | None = None):
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        return parse_matrix(v, f"{self.file}: {self.key(name)}", shape)

    def vector(self, name: str, default: Any = _MISSING, length: int | None = None):
        v = self.raw(name, default)
        if v is default and default is not _MISSING:
            return v
        return parse_vector(v, f"{self.file}: {self.key(name)}", length)

    def done(self) -> None:
        """Refuse any key that was not read."""
        unknown = sorted(set(self.data) - self._seen)
        if unknown:
            raise self.error(unknown[0], "unknown key" + (
                f" (also: {', '.join(unknown[1:])})" if len(unknown) > 1 else ""))


def _kind(v: Any) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean"}.get(
        type(v), type(v).__name__)


def _finite(a: np.ndarray, where: str) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: non-finite number")
    return a


def parse_vector(value: Any, where: str, length: int | None = None) -> np.ndarray:
    """A list of numbers as a float vector."""
    if not isinstance(value, list) or not all(
        isinstance(e, int | float) and not isinstance(e, bool) for e in value
    ):
        raise ConfigError(f"{where}: expected an array of numbers")
    a = _finite(np.array(value, dtype=float), where)
    if length is not None and a.shape != (length,):
        raise ConfigError(f"{where}: expected {length} numbers, got {a.shape[0]}")
    return a


def parse_matrix(value: Any, where: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A matrix written in full or compactly.

    Accepted forms: ``[[a, b], [c, d]]`` (rows); ``{ kron_eye = k, block = [[..]] }`` for
    ``I_k ⊗ block`` (the paper's ``I_2 ⊗ [..]``); ``{ eye = n }`` (optionally ``scale = s``);
    ``{ diag = [..] }``; ``{ zeros = [rows, cols] }``.
    """
    if isinstance(value, dict):
        keys = set(value)
        if keys == {"kron_eye", "block"}:
            k = value["kron_eye"]
            if isinstance(k, bool) or not isinstance(k, int) or k < 1:
                raise ConfigError(f"{where}: kron_eye must be a positive integer")
            a = np.kron(np.eye(k), parse_matrix(value["block"], where + ".block"))
        elif keys in ({"eye"}, {"eye", "scale"}):
            n = value["eye"]
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ConfigError(f"{where}: eye must be a positive integer")
            s = value.get("scale", 1.0)
            if isinstance(s, bool) or not isinstance(s, int | float):
                raise ConfigError(f"{where}: scale must be a number")
            a = float(s) * np.eye(n)
        elif keys == {"diag"}:
            a = np.diag(parse_vector(value["diag"], where + ".diag"))
        elif keys == {"zeros"}:
            rc = value["zeros"]
            if (not isinstance(rc, list) or len(rc) != 2
                    or not all(isinstance(e, int) and not isinstance(e, bool) and e >= 0 for e in rc)):
                raise ConfigError(f"{where}: zeros must be [rows, cols]")
            a = np.zeros(tuple(rc))
        else:
            raise ConfigError(
                f"{where}: a compact matrix is {{kron_eye, block}}, {{eye[, scale]}}, {{diag}} or "
                f"{{zeros}}, got keys {sorted(keys)}")
    elif isinstance(value, list) and value and all(isinstance(r, list) for r in value):
        widths = {len(r) for r in value}
        if len(widths) != 1 or 0 in widths:
            raise ConfigError(f"{where}: rows of a matrix must all have the same, non-zero length")
        if not all(isinstance(e, int | float) and not isinstance(e, bool) for r in value for e in r):
            raise ConfigError(f"{where}: a matrix holds numbers only")
        a = np.array(value, dtype=float)
    else:
        raise ConfigError(f"{where}: expected a matrix ([[..], [..]] or a compact table)")
    _finite(a, where)
    if shape is not None and a.shape != shape:
        raise ConfigError(f"{where}: expected shape {shape[0]}x{shape[1]}, got {a.shape[0]}x{a.shape[1]}")
    return a
