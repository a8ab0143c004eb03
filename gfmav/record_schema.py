"""The fixed parts of the ``gfmav.run`` recording format (described in :mod:`gfmav.record`):
its name and versions, the recording's name in a run folder, the topics, the typed sample
messages (their ROS 2 schemas and CDR byte layout), the JSON schemas, and how the JSON
records hold NaN and infinity.

Imports numpy and gfmav's version only: the writer (:mod:`gfmav.record`) and the reader
(:mod:`gfmav.record_read`) import it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from gfmav import __version__

FORMAT = "gfmav.run"
VERSION = 2
"""The version written; version 1 files are still read (:data:`READ_VERSIONS`)."""
READ_VERSIONS = (1, 2)
RUN_FILE = "run.mcap"
"""Name of the recording inside a run folder."""

_LIBRARY = f"gfmav/{__version__}"
TOPIC_META = "/gfmav/meta"
TOPIC_END = "/gfmav/end"
TOPIC_FOLLOWER = "/gfmav/follower/"
TOPIC_LEADER = "/gfmav/leader/"
TOPIC_GROUP = "/gfmav/group/"
TOPIC_LEADERS = "/gfmav/leaders"

_GROUP_FIELDS = ("y", "h_y", "eta", "x", "xhat", "u", "force", "alt_m")
_LEADERS_FIELDS = ("x0", "y0", "alt_m")
ROS2_SCHEMAS: dict[str, str] = {
    "gfmav/msg/GroupSample": "\n".join([
        "# One sample of every follower of one group; arrays are row-major (followers, width)",
        "# with the widths and row order in the run description (/gfmav/meta).",
        "uint32 k  # sample index",
        "float64 t  # mission time, s",
        "float64[] y  # (M_g, p) output [north, east], m",
        "float64[] h_y  # (M_g, p) output formation offset C0 h_i, m",
        "float64[] eta  # (M_g, n0) leader-observer state",
        "float64[] x  # (M_g, n) follower state, NaN-padded",
        "float64[] xhat  # (M_g, n) state-observer state, NaN-padded",
        "float64[] u  # (M_g, m) law output before bounds, NaN-padded",
        "float64[] force  # (M_g, p) potential-field force sum",
        "float64[] alt_m  # (M_g,) altitude, m"]),
    "gfmav/msg/LeaderSample": "\n".join([
        "# One sample of every leader, rows in the order of leader_ids (/gfmav/meta).",
        "uint32 k  # sample index",
        "float64 t  # mission time, s",
        "float64[] x0  # (N, n0) leader state",
        "float64[] y0  # (N, p) leader output [north, east], m",
        "float64[] alt_m  # (N,) altitude, m"]),
}
"""The typed sample messages (ROS 2 ``.msg`` syntax; CDR little-endian on the wire)."""
_CDR_LE = b"\x00\x01\x00\x00"


def cdr_dtype(sizes: dict[str, int]) -> np.dtype:
    """The byte layout of one CDR message ``uint32 k, float64 t, float64[] <name>...`` whose
    arrays have the given lengths: a numpy structured dtype (little-endian, encapsulation
    header included), so whole channels encode and decode as arrays.

    CDR aligns each primitive to its size, counted from the end of the 4-byte header; a
    sequence is a ``uint32`` length and its elements.
    """
    names, formats, offsets = ["cdr_header", "k", "t"], ["V4", "<u4", "<f8"], [0, 4, 12]
    off = 16  # body offset: k at 0, t at 8 (aligned), next at 16
    for name, n in sizes.items():
        off += -off % 4
        names.append(f"{name}_len"), formats.append("<u4"), offsets.append(4 + off)
        off += 4
        if n:
            off += -off % 8
            names.append(name), formats.append((np.float64, (n,))), offsets.append(4 + off)
            off += 8 * n
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": 4 + off})


def _cdr_records(dtype: np.dtype, k0: int, t: np.ndarray, arrays: dict[str, np.ndarray]
                 ) -> np.ndarray:
    """(K,) messages of ``dtype``: samples ``k0...`` at times ``t`` with arrays (K, ...)."""
    rec = np.zeros(len(t), dtype=dtype)
    rec["cdr_header"] = np.frombuffer(_CDR_LE, dtype="V4")[0]
    rec["k"] = np.arange(k0, k0 + len(t))
    rec["t"] = t
    for name, a in arrays.items():
        a = np.asarray(a, dtype=float).reshape(len(t), -1)
        rec[f"{name}_len"] = a.shape[1]
        if a.shape[1]:
            rec[name] = a
    return rec

_NUM = {"anyOf": [{"type": "number"}, {"type": "null"}, {"enum": ["inf", "-inf"]}]}
_VEC = {"type": "array", "items": _NUM}
_STRS = {"type": "array", "items": {"type": "string"}}


def _obj(title: str, description: str, props: dict) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": description, "type": "object", "properties": props,
            "required": list(props)}


SCHEMAS: dict[str, dict] = {
    "gfmav.RunMeta": _obj("gfmav.RunMeta", "What the run is: agents, groups, safety pairs.", {
        "format": {"const": FORMAT}, "version": {"type": "integer"},
        "mission": {"type": "string"}, "source": {"type": "string"},
        "safety": {"type": "boolean", "description": "law (21) if true, law (5) if false"},
        "follower_ids": _STRS, "follower_group": _STRS, "leader_ids": _STRS,
        "leader_group": _STRS,
        "pairs": {"type": "array", "items": {"type": "array", "items": {"type": "integer"},
                                             "minItems": 2, "maxItems": 2},
                  "description": "follower index pairs carrying potential fields"},
        "D_CA_min_m": {"type": "number"}, "D_CM_max_m": {"type": "number"},
        "extra": {"type": "object"},
    }),
    "gfmav.FollowerSample": _obj("gfmav.FollowerSample", "One follower at one sample.", {
        "k": {"type": "integer", "description": "sample index"},
        "t": {"type": "number", "description": "mission time, s"},
        "y": {**_VEC, "description": "output [north, east], m"},
        "h_y": {**_VEC, "description": "output formation offset C0 h_i, m"},
        "eta": {**_VEC, "description": "leader-observer state"},
        "x": {**_VEC, "description": "follower state (null-padded)"},
        "xhat": {**_VEC, "description": "state-observer state (null-padded)"},
        "u": {**_VEC, "description": "law output before bounds (null-padded)"},
        "F": {**_VEC, "description": "potential-field force sum"},
        "alt_m": {**_NUM, "description": "altitude, m"},
    }),
    "gfmav.LeaderSample": _obj("gfmav.LeaderSample", "One leader at one sample.", {
        "k": {"type": "integer", "description": "sample index"},
        "t": {"type": "number", "description": "mission time, s"},
        "x0": {**_VEC, "description": "leader state"},
        "y0": {**_VEC, "description": "leader output [north, east], m"},
        "alt_m": {**_NUM, "description": "altitude, m"},
    }),
    "gfmav.RunEnd": _obj("gfmav.RunEnd", "Written when the recording is closed.", {
        "samples": {"type": "integer"}, "wall_time_s": {"type": "number"},
        "extra": {"type": "object"},
    }),
}


def _num(v: float):
    if math.isfinite(v):
        return v
    if math.isnan(v):
        return None
    return "inf" if v > 0 else "-inf"


def _vec(a) -> list:
    a = np.asarray(a, dtype=float).reshape(-1)
    if np.isfinite(a).all():
        return a.tolist()
    return [_num(v) for v in a.tolist()]


def _unnum(v) -> float:
    if v is None:
        return math.nan
    if isinstance(v, str):
        if v in ("inf", "-inf"):
            return float(v)
        raise ValueError(f"unexpected string {v!r} in a number field")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"unexpected {type(v).__name__} in a number field")
    return float(v)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON-serialisable")


def _dumps(obj) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"),
                      default=_json_default).encode()


def _clean_extra(extra: dict) -> dict:
    """``extra`` as JSON can hold it (NaN/∞ become null/strings), via a JSON round trip."""
    def fix(o):
        if isinstance(o, dict):
            return {str(k): fix(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [fix(v) for v in o]
        if isinstance(o, float):
            return _num(o)
        return o
    return fix(json.loads(json.dumps(extra, default=_json_default)))


def _ns(t: float) -> int:
    return max(0, int(round(t * 1e9)))
