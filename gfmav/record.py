"""Run recordings: one MCAP file per run, offline or live, that Foxglove and PlotJuggler open.

Every run — ``gfmav simulate``, ``gfmav run``, ``gfmav demo`` — is stored the same way, so
``gfmav report`` reads them all with the same code. A run folder holds the file as
``DIR/run.mcap`` (:data:`RUN_FILE`).

Format ``gfmav.run`` version 2
------------------------------
An `MCAP <https://mcap.dev>`_ file. The samples are typed ROS 2 messages (``message_encoding
= "cdr"``, schema ``encoding = "ros2msg"``, :data:`ROS2_SCHEMAS`), one message per sample
and group carrying every follower of the group as flat arrays, so Foxglove and PlotJuggler
decode and plot them without gfmav, and gfmav reads a whole channel back with one
``numpy.frombuffer`` (every message of a channel has the same layout). The run description
and the end record are JSON (``jsonschema``). The header's ``library`` field starts with
``gfmav/``. Chunks are zstd-compressed, at most :data:`CHUNK_SIZE` bytes before
compression (closed after the message that passes it), and laid out as the ``mcap``
package's ``Writer`` lays them out (:class:`gfmav.mcap_blocks.BlockWriter` writes them, a
block of samples at a time); a live recorder also closes one at least every
:data:`FLUSH_PERIOD_S` of mission time, so a recorder that is killed leaves a file whose
complete chunks can still be read. Messages appear in sample order: every group, then the leaders, of sample ``k``
before sample ``k + 1``.

``log_time`` and ``publish_time`` of every message are the mission time in nanoseconds
(``max(0, round(t · 1e9))``); the exact float is in the payload's ``t``.

``/gfmav/meta`` — one JSON message, first in the file (schema ``gfmav.RunMeta``):

    ``format`` (``"gfmav.run"``), ``version`` (2), ``mission`` (name), ``source``
    (``simulate`` / ``run`` / ``demo``), ``safety`` (true: law (21), false: law (5)),
    ``follower_ids``, ``follower_group`` (group id of each follower), ``leader_ids``,
    ``leader_group``, ``pairs`` (follower index pairs ``[i, j]`` that carry potential
    fields, indices into ``follower_ids``), ``D_CA_min_m``, ``D_CM_max_m`` (the safe band),
    ``widths`` (``p``, ``n0``, ``n``, ``m``: the row length of each array below), ``groups``
    (per group: ``id``, ``topic`` and ``followers``, indices into ``follower_ids`` in the
    order of the message's rows), ``extra`` (free-form run information).

``/gfmav/group/<group id>`` — one message per sample (``gfmav/msg/GroupSample``)::

    uint32 k          # sample index (0, 1, ...)
    float64 t         # mission time [s]
    float64[] y       # (M_g, p) row-major: output = horizontal position [north, east] [m]
    float64[] h_y     # (M_g, p) output formation offset C0 h_i [m]
    float64[] eta     # (M_g, n0) leader-observer state (leader order [p_x, v_x, p_y, v_y])
    float64[] x       # (M_g, n) follower state in the profile's order, NaN-padded
    float64[] xhat    # (M_g, n) state-observer state, NaN-padded
    float64[] u       # (M_g, m) law output before any bound (profile's input), NaN-padded
    float64[] force   # (M_g, p) potential-field force sum F_i
    float64[] alt_m   # (M_g,) altitude [m]

``/gfmav/leaders`` — one message per sample (``gfmav/msg/LeaderSample``)::

    uint32 k
    float64 t
    float64[] x0      # (N, n0) leader state
    float64[] y0      # (N, p) leader output [north, east] [m]
    float64[] alt_m   # (N,) [m]

``/gfmav/end`` — one JSON message when the recorder is closed (schema ``gfmav.RunEnd``):

    ``samples`` (count written), ``wall_time_s`` (wall-clock duration of the run [s]),
    ``extra`` (merged over the meta's ``extra``: loop statistics known only at the end).

Numbers are IEEE doubles (NaN marks padding and missing values), so a run read back is
bit-for-bit the run written. JSON has no NaN or infinity: in the JSON records NaN is
``null`` and ±∞ the strings ``"inf"`` / ``"-inf"``.

Version 1 (one JSON message per sample and agent on ``/gfmav/follower/<id>`` and
``/gfmav/leader/<id>``) is still read.

Reading
-------
:func:`read_recording` reads the file linearly, record by record, and stops at the first
damage (a cut-off file, a failed chunk CRC, an undecodable record). Samples that all agents
completed before the damage are returned, with :attr:`Recording.complete` false and
:attr:`Recording.problem` saying what happened; :func:`read_run` does the same and issues a
:class:`RecordingWarning`. A file that is not a gfmav recording, or holds no complete
sample, raises :class:`~gfmav.errors.RecordingError`.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import RecordLengthLimitExceeded
from mcap.records import Channel, Footer, Header, Message
from mcap.stream_reader import StreamReader

from gfmav import __version__
from gfmav.errors import RecordingError
from gfmav.mcap_blocks import BlockWriter
from gfmav.run import RunData

__all__ = [
    "FORMAT", "VERSION", "RUN_FILE", "FLUSH_PERIOD_S", "SCHEMAS", "RunMeta", "RunRecorder",
    "Recording", "RecordingWarning", "write_run", "read_run", "read_recording",
    "find_recording", "CHUNK_SIZE",
]

FORMAT = "gfmav.run"
VERSION = 2
"""The version written; version 1 files are still read (:data:`READ_VERSIONS`)."""
READ_VERSIONS = (1, 2)
RUN_FILE = "run.mcap"
"""Name of the recording inside a run folder."""
FLUSH_PERIOD_S = 0.5
"""Mission time between two chunk flushes of a :class:`RunRecorder`: what a kill can lose."""
CHUNK_SIZE = 256 * 1024
"""Upper bound on an (uncompressed) chunk, whatever the flush period."""
ZSTD_LEVEL = 3
"""The chunks' zstd level."""
SLAB_BYTES = 4 << 20
SLAB_SAMPLES = 10
"""Messages built at a time by :meth:`RunRecorder.add_samples`: ``SLAB_BYTES`` of them, at
least ``SLAB_SAMPLES`` samples (1,000 followers × 40 s: 0.66-0.70 s to write with 4 MiB
slabs, 0.80-0.84 s with 16 MiB; 10,000 × 10 s: 3.1 s with 4 MiB, two samples a slab, 1.65-
1.70 s with 16 MiB, ten)."""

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


class RecordingWarning(UserWarning):
    """A recording was cut off or damaged; only the samples before the damage were read."""


@dataclass(frozen=True)
class RunMeta:
    """What a recorder needs before the first sample (the ``/gfmav/meta`` message)."""

    mission: str
    source: str
    """``simulate``, ``run`` or ``demo``."""
    safety: bool
    follower_ids: list[str]
    leader_ids: list[str]
    follower_group: list[str]
    leader_group: list[str]
    pairs: np.ndarray
    """(P, 2) follower index pairs that carry potential fields."""
    D_CA_min: float
    """m"""
    D_CM_max: float
    """m"""
    extra: dict = field(default_factory=dict)
    widths: dict[str, int] | None = None
    """Row lengths ``p``, ``n0``, ``n`` (widest state), ``m`` (widest input); None: taken
    from the first sample (the description is then written with it)."""

    @classmethod
    def from_run(cls, run: RunData) -> RunMeta:
        return cls(mission=run.mission, source=run.source, safety=run.safety,
                   follower_ids=list(run.follower_ids), leader_ids=list(run.leader_ids),
                   follower_group=list(run.follower_group),
                   leader_group=list(run.leader_group), pairs=np.asarray(run.pairs),
                   D_CA_min=run.D_CA_min, D_CM_max=run.D_CM_max, extra=dict(run.extra),
                   widths={"p": run.y.shape[2], "n0": run.x0.shape[2], "n": run.x.shape[2],
                           "m": run.u.shape[2]})

    def groups(self) -> dict[str, list[int]]:
        """Follower indices of each group, groups in order of first appearance."""
        out: dict[str, list[int]] = {}
        for i, g in enumerate(self.follower_group):
            out.setdefault(g, []).append(i)
        return out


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


def _padded(rows, width: int) -> np.ndarray:
    """(A, width) from per-agent vectors of their own sizes (NaN-padded) or an array."""
    if isinstance(rows, np.ndarray) and rows.ndim == 2 and rows.shape[1] == width:
        return rows.astype(float, copy=False)
    out = np.full((len(rows), width), np.nan)
    for i, v in enumerate(rows):
        v = np.asarray(v, dtype=float).reshape(-1)
        if len(v) > width:
            raise ValueError(f"row {i} has {len(v)} values; the recording's width is {width}")
        out[i, : len(v)] = v
    return out


class RunRecorder:
    """Streaming writer of a recording: one :meth:`add_sample` per sample (or
    :meth:`add_samples` for many), then :meth:`close`.

    Samples reach the file in chunks closed at least every ``flush_period_s`` of mission
    time (and whenever a chunk exceeds ``chunk_size`` bytes), so a process killed without
    :meth:`close` leaves every flushed sample readable by :func:`read_run`.

    Usable as a context manager; the file is closed (and its index written) on exit, also
    when the block raises.
    """

    def __init__(self, path: str | Path, meta: RunMeta, flush_period_s: float = FLUSH_PERIOD_S,
                 chunk_size: int = CHUNK_SIZE):
        self.path = Path(path)
        self.meta = meta
        self.flush_period_s = float(flush_period_s)
        self.samples = 0
        self._t_flush: float | None = None
        self._t_last = 0.0
        self._closed = False
        self._wall0 = time.perf_counter()
        self._groups = meta.groups()
        self._layout: dict | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        try:
            self._writer = BlockWriter(self._file, chunk_size=chunk_size, level=ZSTD_LEVEL)
            self._writer.start(profile="ros2", library=f"{_LIBRARY}; mcap-python")
            w = self._writer
            sid = {name: w.register_schema(name, "jsonschema", _dumps(SCHEMAS[name]))
                   for name in ("gfmav.RunMeta", "gfmav.RunEnd")}
            sid.update({name: w.register_schema(name, "ros2msg", text.encode())
                        for name, text in ROS2_SCHEMAS.items()})
            self._ch_meta = w.register_channel(TOPIC_META, "json", sid["gfmav.RunMeta"])
            self._ch_g = {g: w.register_channel(TOPIC_GROUP + g, "cdr",
                                                sid["gfmav/msg/GroupSample"])
                          for g in self._groups}
            self._ch_l = w.register_channel(TOPIC_LEADERS, "cdr", sid["gfmav/msg/LeaderSample"])
            self._ch_end = w.register_channel(TOPIC_END, "json", sid["gfmav.RunEnd"])
            if meta.widths is not None:
                self._describe(meta.widths)
        except BaseException:
            self._file.close()
            raise

    def _describe(self, widths: dict[str, int]) -> None:
        """Write the run description and fix the message layouts."""
        meta = self.meta
        widths = {k: int(widths[k]) for k in ("p", "n0", "n", "m")}
        p, n0, n, m = (widths[k] for k in ("p", "n0", "n", "m"))
        group_sizes = {"y": p, "h_y": p, "eta": n0, "x": n, "xhat": n, "u": m, "force": p,
                       "alt_m": 1}
        self._layout = {
            "widths": widths,
            "group": {g: cdr_dtype({k: len(idx) * w for k, w in group_sizes.items()})
                      for g, idx in self._groups.items()},
            "leaders": cdr_dtype({k: len(meta.leader_ids) * w
                                  for k, w in {"x0": n0, "y0": p, "alt_m": 1}.items()}),
        }
        pairs = np.asarray(meta.pairs, dtype=int).reshape(-1, 2)
        self._writer.add_message(self._ch_meta, 0, _dumps({
            "format": FORMAT, "version": VERSION, "mission": meta.mission,
            "source": meta.source, "safety": bool(meta.safety),
            "follower_ids": list(meta.follower_ids),
            "follower_group": list(meta.follower_group),
            "leader_ids": list(meta.leader_ids), "leader_group": list(meta.leader_group),
            "pairs": pairs.tolist(), "D_CA_min_m": float(meta.D_CA_min),
            "D_CM_max_m": float(meta.D_CM_max), "widths": widths,
            "groups": [{"id": g, "topic": TOPIC_GROUP + g, "followers": idx}
                       for g, idx in self._groups.items()],
            "extra": _clean_extra(meta.extra),
        }), 0)
        # The run description gets a chunk of its own: a file cut anywhere after it is
        # still recognisable as this run.
        self._writer.flush()

    def add_sample(self, t: float, *, y, h_y, eta, x, xhat, u, F, follower_alt_m,
                   x0, y0, leader_alt_m) -> None:
        """Append one sample of every agent.

        Follower arrays have one row per follower in ``meta.follower_ids`` order: ``y``,
        ``h_y``, ``F`` (M, p), ``eta`` (M, n0), ``x``, ``xhat`` (M, n_max), ``u`` (M, m_max)
        — or, for ``x``, ``xhat`` and ``u``, a list of per-follower vectors of their own
        sizes —, ``follower_alt_m`` (M,). Leader arrays: ``x0`` (N, n0), ``y0`` (N, p),
        ``leader_alt_m`` (N,). NaN is allowed anywhere.
        """
        if self._closed:
            raise ValueError(f"{self.path}: recorder is closed")
        if self._layout is None:
            self._describe({"p": np.shape(y)[1], "n0": np.shape(x0)[1],
                            "n": max(len(np.ravel(v)) for v in x) if len(x) else 0,
                            "m": max(len(np.ravel(v)) for v in u) if len(u) else 0})
        wd = self._layout["widths"]
        self.add_samples(np.array([float(t)]), y=np.asarray(y, float)[None],
                         h_y=np.asarray(h_y, float)[None], eta=np.asarray(eta, float)[None],
                         x=_padded(x, wd["n"])[None], xhat=_padded(xhat, wd["n"])[None],
                         u=_padded(u, wd["m"])[None], F=np.asarray(F, float)[None],
                         follower_alt_m=np.asarray(follower_alt_m, float).reshape(1, -1),
                         x0=np.asarray(x0, float)[None], y0=np.asarray(y0, float)[None],
                         leader_alt_m=np.asarray(leader_alt_m, float).reshape(1, -1))

    def add_samples(self, t, *, y, h_y, eta, x, xhat, u, F, follower_alt_m, x0, y0,
                    leader_alt_m) -> None:
        """Append K samples at once: the arrays of :class:`~gfmav.run.RunData` (K leading)."""
        if self._closed:
            raise ValueError(f"{self.path}: recorder is closed")
        t = np.asarray(t, dtype=float).reshape(-1)
        if self._layout is None:
            self._describe({"p": y.shape[2], "n0": x0.shape[2], "n": x.shape[2],
                            "m": u.shape[2]})
        K, k0 = len(t), self.samples
        ns = np.maximum(0, np.round(t * 1e9)).astype(np.int64)
        layouts = [*(self._layout["group"][g] for g in self._groups), self._layout["leaders"]]
        channels = [*(self._ch_g[g] for g in self._groups), self._ch_l]
        # a few MiB of messages at a time: small arrays that the allocator reuses cost far
        # less than one that spans the run (whose every page is touched fresh), and enough
        # samples that a block's work per channel is shared by many (10,000 followers: 101)
        slab = max(SLAB_SAMPLES, SLAB_BYTES // sum(dt.itemsize for dt in layouts))
        a, t_flush = 0, self._t_flush
        while a < K:
            # ... ending at the sample after which _sampled flushes
            b = a
            while b < min(K, a + slab) - 1:
                if t_flush is None:
                    t_flush = float(t[b])
                elif float(t[b]) - t_flush >= self.flush_period_s:
                    t_flush = float(t[b])
                    break
                b += 1
            s = slice(a, b + 1)
            data = []
            for g, idx in self._groups.items():
                data.append(_cdr_records(self._layout["group"][g], k0 + a, t[s], {
                    "y": y[s, idx], "h_y": h_y[s, idx], "eta": eta[s, idx], "x": x[s, idx],
                    "xhat": xhat[s, idx], "u": u[s, idx], "force": F[s, idx],
                    "alt_m": follower_alt_m[s, idx]}))
            data.append(_cdr_records(self._layout["leaders"], k0 + a, t[s],
                                     {"x0": x0[s], "y0": y0[s], "alt_m": leader_alt_m[s]}))
            self._writer.add_block(channels, [r.view(np.uint8).reshape(b + 1 - a, -1)
                                              for r in data],
                                   ns[s], ns[s], np.arange(k0 + a, k0 + b + 1))
            for k in range(a, b + 1):
                self._sampled(float(t[k]))
            a = b + 1

    def _sampled(self, t: float) -> None:
        self.samples += 1
        self._t_last = t
        if self._t_flush is None:
            self._t_flush = t
        elif t - self._t_flush >= self.flush_period_s:
            self.flush()
            self._t_flush = t

    def flush(self) -> None:
        """Close the current chunk and push it to the operating system."""
        if not self._closed:
            self._writer.flush()

    def close(self, wall_time_s: float | None = None, extra: dict | None = None) -> None:
        """Write ``/gfmav/end`` and the MCAP index, and close the file. Idempotent.

        ``wall_time_s`` defaults to the time since the recorder was created; ``extra`` is
        merged over the meta's ``extra`` when read.
        """
        if self._closed:
            return
        self._closed = True
        try:
            if wall_time_s is None:
                wall_time_s = time.perf_counter() - self._wall0
            ns = _ns(self._t_last)
            self._writer.add_message(self._ch_end, ns, _dumps({
                "samples": self.samples, "wall_time_s": float(wall_time_s),
                "extra": _clean_extra(extra or {})}), ns)
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_run(run: RunData, path: str | Path) -> Path:
    """Write ``run`` as a recording at ``path`` (a ``.mcap`` file). Returns the path."""
    path = Path(path)
    with RunRecorder(path, RunMeta.from_run(run), flush_period_s=math.inf) as rec:
        rec.add_samples(run.t, y=run.y, h_y=run.h_y, eta=run.eta, x=run.x, xhat=run.xhat,
                        u=run.u, F=run.F, follower_alt_m=run.follower_alt_m, x0=run.x0,
                        y0=run.y0, leader_alt_m=run.leader_alt_m)
        rec.close(wall_time_s=run.wall_time_s)
    return path


@dataclass(eq=False)
class Recording:
    """A recording read back: the run, and whether the file held all of it."""

    path: Path
    """The ``.mcap`` file read."""
    run: RunData
    complete: bool
    """False when the file was cut off or damaged (or its recorder never closed)."""
    problem: str | None = None
    """What was wrong, in one line, when not complete."""

    @property
    def samples(self) -> int:
        return len(self.run.t)

    def warning(self) -> str | None:
        """The one-line message a user sees for an incomplete recording, else None."""
        if self.complete:
            return None
        t = self.run.t
        return (f"{self.path}: recording is incomplete ({self.problem}); read the first "
                f"{len(t)} samples, t = {t[0]:.6g} to {t[-1]:.6g} s")


def find_recording(path: str | Path) -> Path:
    """The recording of a run: ``path`` itself if a file, ``path/run.mcap`` if a folder.

    Raises
    ------
    RecordingError
        Neither exists.
    """
    p = Path(path)
    if p.is_dir():
        f = p / RUN_FILE
        if f.is_file():
            return f
        raise RecordingError(f"{p}: folder holds no recording ({RUN_FILE})")
    if p.is_file():
        return p
    raise RecordingError(f"{p}: no such recording file or run folder")


_FOLLOWER_FIELDS = ("y", "h_y", "eta", "x", "xhat", "u", "F")
_LEADER_FIELDS = ("x0", "y0")


def _check_sample(d, fields: tuple[str, ...], k: int, topic: str) -> dict:
    if not isinstance(d, dict):
        raise ValueError(f"{topic}: a sample is not a JSON object")
    if d.get("k") != k:
        raise ValueError(f"{topic}: sample {d.get('k')!r} where {k} was expected")
    for name in ("t", "alt_m", *fields):
        if name not in d:
            raise ValueError(f"{topic}: sample {k} has no field {name!r}")
    for name in fields:
        if not isinstance(d[name], list):
            raise ValueError(f"{topic}: sample {k} field {name!r} is not an array")
    return d


def _parse_meta(file: Path, data: bytes) -> dict:
    try:
        meta = json.loads(data)
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise RecordingError(f"{file}: {TOPIC_META} is not a {FORMAT} description")
        if meta.get("version") not in READ_VERSIONS:
            raise RecordingError(f"{file}: {FORMAT} version {meta.get('version')!r} is not "
                                 f"supported (this gfmav reads versions "
                                 f"{', '.join(map(str, READ_VERSIONS))})")
        keys = ["mission", "source", "safety", "follower_ids", "follower_group",
                "leader_ids", "leader_group", "pairs", "D_CA_min_m", "D_CM_max_m"]
        if meta["version"] >= 2:
            keys += ["widths", "groups"]
        for key in keys:
            if key not in meta:
                raise RecordingError(f"{file}: {TOPIC_META} has no field {key!r}")
        if meta["version"] >= 2:
            meta["_layout"] = _layout_of(file, meta)
        return meta
    except ValueError as exc:
        if isinstance(exc, RecordingError):
            raise
        raise RecordingError(f"{file}: {TOPIC_META} is not valid JSON ({exc})") from None


def _layout_of(file: Path, meta: dict) -> dict:
    """The byte layout of each sample channel of a version-2 recording, from its description."""
    try:
        w = {k: int(meta["widths"][k]) for k in ("p", "n0", "n", "m")}
        M, N = len(meta["follower_ids"]), len(meta["leader_ids"])
        groups = {str(g["topic"]): [int(i) for i in g["followers"]] for g in meta["groups"]}
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{file}: {TOPIC_META} 'widths' or 'groups' is malformed "
                             f"({type(exc).__name__} {exc})") from None
    if sorted(i for idx in groups.values() for i in idx) != list(range(M)) or min(w.values()) < 0:
        raise RecordingError(f"{file}: {TOPIC_META} 'groups' do not cover the {M} followers "
                             f"once each")
    sizes = {"y": w["p"], "h_y": w["p"], "eta": w["n0"], "x": w["n"], "xhat": w["n"],
             "u": w["m"], "force": w["p"], "alt_m": 1}
    out = {topic: (idx, cdr_dtype({k: len(idx) * v for k, v in sizes.items()}))
           for topic, idx in groups.items()}
    out[TOPIC_LEADERS] = (list(range(N)), cdr_dtype({"x0": N * w["n0"], "y0": N * w["p"],
                                                     "alt_m": N}))
    return {"widths": w, "channels": out}


def _array(file: Path, rows: list, name: str) -> np.ndarray:
    """(T, A, width) float array of per-agent vectors, NaN-padded to the widest."""
    try:
        return np.array(rows, dtype=float)
    except ValueError:
        pass  # ragged: agents of different sizes
    try:
        width = max((len(v) for r in rows for v in r), default=0)
        out = np.full((len(rows), len(rows[0]) if rows else 0, width), np.nan)
        for k, r in enumerate(rows):
            for i, v in enumerate(r):
                out[k, i, : len(v)] = np.asarray(v, dtype=float)
        return out
    except (ValueError, TypeError) as exc:
        raise RecordingError(f"{file}: field {name!r} holds a value that is not a number "
                             f"({exc})") from None


def _damage(exc: Exception, pos: int, last_end: int, size: int) -> str:
    if last_end >= size:
        return f"file ends after {size} bytes without its index: it was never closed"
    if pos >= size:
        return f"file ends inside a record at byte {size}"
    if isinstance(exc, RecordLengthLimitExceeded):
        # The limit is the file size: the record would run past the end of the file.
        return f"file ends inside a record that starts near byte {pos} of {size}"
    return f"damaged near byte {pos} of {size}: {type(exc).__name__} {exc}".rstrip()


def read_recording(path: str | Path) -> Recording:
    """Read a recording (a file, or a run folder holding ``run.mcap``), up to any damage.

    Raises
    ------
    RecordingError
        The path holds no MCAP file, the MCAP file is not a gfmav recording, or it ends
        before its first complete sample.
    """
    file = find_recording(path)
    size = file.stat().st_size
    header: Header | None = None
    meta: dict | None = None
    end: dict | None = None
    topics: dict[int, str] = {}
    fmsgs: dict[str, list] = {}
    lmsgs: dict[str, list] = {}
    blobs: dict[str, list[bytes]] = {}
    footer = False
    problem: str | None = None
    last_end = 0
    with open(file, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=max(size, 1))
        try:
            for rec in reader.records:
                last_end = f.tell()
                if isinstance(rec, Header):
                    header = rec
                elif isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Footer):
                    footer = True
                elif isinstance(rec, Message):
                    topic = topics.get(rec.channel_id)
                    if topic is None:
                        raise ValueError(f"message on undeclared channel {rec.channel_id}")
                    if topic == TOPIC_META:
                        meta = _parse_meta(file, rec.data)
                        fmsgs = {i: [] for i in meta["follower_ids"]}
                        lmsgs = {i: [] for i in meta["leader_ids"]}
                        if "_layout" in meta:
                            blobs = {c: [] for c in meta["_layout"]["channels"]}
                    elif meta is None:
                        continue
                    elif "_layout" in meta:
                        lst = blobs.get(topic)
                        if lst is not None:
                            want = meta["_layout"]["channels"][topic][1].itemsize
                            if len(rec.data) != want:
                                raise ValueError(f"{topic}: message {len(lst)} has "
                                                 f"{len(rec.data)} bytes, not {want}")
                            lst.append(rec.data)
                        elif topic == TOPIC_END:
                            end = json.loads(rec.data)
                            if not isinstance(end, dict):
                                raise ValueError(f"{TOPIC_END} is not a JSON object")
                    elif topic.startswith(TOPIC_FOLLOWER):
                        lst = fmsgs.get(topic[len(TOPIC_FOLLOWER):])
                        if lst is not None:
                            lst.append(_check_sample(json.loads(rec.data), _FOLLOWER_FIELDS,
                                                     len(lst), topic))
                    elif topic.startswith(TOPIC_LEADER):
                        lst = lmsgs.get(topic[len(TOPIC_LEADER):])
                        if lst is not None:
                            lst.append(_check_sample(json.loads(rec.data), _LEADER_FIELDS,
                                                     len(lst), topic))
                    elif topic == TOPIC_END:
                        end = json.loads(rec.data)
                        if not isinstance(end, dict):
                            raise ValueError(f"{TOPIC_END} is not a JSON object")
        except RecordingError:
            raise
        except Exception as exc:  # noqa: BLE001
            # The mcap reader reports a cut-off or damaged file through many types
            # (EndOfFile, struct.error, CRCValidationError, zstd and UTF-8 errors, record
            # length limits); each means the same here: the readable data ends at this point.
            if header is None:
                raise RecordingError(f"{file}: not an MCAP file") from None
            problem = _damage(exc, f.tell(), last_end, size)
    if header is None:
        raise RecordingError(f"{file}: not an MCAP file")
    if meta is None:
        if header.library.startswith("gfmav/") and not footer:
            raise RecordingError(f"{file}: gfmav recording cut off before its run "
                                 f"description ({problem or 'no data'})")
        raise RecordingError(f"{file}: not a gfmav recording (no {TOPIC_META} message)")
    if "_layout" in meta:
        counts = [len(v) for v in blobs.values()]
    else:
        counts = [len(v) for v in (*fmsgs.values(), *lmsgs.values())]
    K = min(counts, default=0)
    if K == 0:
        raise RecordingError(f"{file}: recording holds no complete sample"
                             + (f" ({problem})" if problem else ""))
    if problem is None:
        if end is None:
            problem = "its recorder was not closed"
        elif end.get("samples") != K or max(counts) != K:
            problem = (f"{end.get('samples')} samples announced, {K} complete for every "
                       f"agent")
    if "_layout" in meta:
        run = _build_run_v2(file, meta, end, blobs, K)
    else:
        run = _build_run(file, meta, end, fmsgs, lmsgs, K)
    return Recording(path=file, run=run, complete=problem is None, problem=problem)


def _build_run(file: Path, meta: dict, end: dict | None, fmsgs: dict, lmsgs: dict,
               K: int) -> RunData:
    fids, lids = meta["follower_ids"], meta["leader_ids"]
    F = [fmsgs[i][:K] for i in fids]
    L = [lmsgs[j][:K] for j in lids]
    first = F[0] if F else L[0]
    t = np.array([_unnum(d["t"]) for d in first], dtype=float)

    def fol(name):
        return _array(file, [[F[i][k][name] for i in range(len(F))] for k in range(K)], name)

    def lea(name):
        return _array(file, [[L[j][k][name] for j in range(len(L))] for k in range(K)], name)

    def alt(agents):
        try:
            return np.array([[a[k]["alt_m"] for a in agents] for k in range(K)],
                            dtype=float).reshape(K, len(agents))
        except (ValueError, TypeError) as exc:
            raise RecordingError(f"{file}: field 'alt_m' holds a value that is not a "
                                 f"number ({exc})") from None

    extra, wall = _run_info(meta, end)
    return RunData(
        mission=str(meta["mission"]), source=str(meta["source"]), safety=bool(meta["safety"]),
        follower_ids=[str(i) for i in fids], leader_ids=[str(j) for j in lids],
        follower_group=[str(g) for g in meta["follower_group"]],
        leader_group=[str(g) for g in meta["leader_group"]],
        t=t, y=fol("y"), h_y=fol("h_y"), x0=lea("x0"), y0=lea("y0"), eta=fol("eta"),
        x=fol("x"), xhat=fol("xhat"), u=fol("u"), F=fol("F"),
        follower_alt_m=alt(F), leader_alt_m=alt(L),
        pairs=np.array(meta["pairs"], dtype=int).reshape(-1, 2),
        D_CA_min=float(meta["D_CA_min_m"]), D_CM_max=float(meta["D_CM_max_m"]),
        wall_time_s=wall, extra=extra,
    )


def _run_info(meta: dict, end: dict | None) -> tuple[dict, float]:
    extra = dict(meta.get("extra") or {})
    wall = 0.0
    if isinstance(end, dict):
        extra.update(end.get("extra") or {})
        wall = float(end.get("wall_time_s") or 0.0)
    return extra, wall


def _field(rec: np.ndarray, name: str, K: int, A: int, width: int) -> np.ndarray:
    """(K, A, width) view of one array field of K decoded messages."""
    if width * A == 0:
        return np.empty((K, A, width))
    return rec[name].reshape(K, A, width)


def _build_run_v2(file: Path, meta: dict, end: dict | None, blobs: dict, K: int) -> RunData:
    """The run from the sample channels' bytes: one ``frombuffer`` per channel."""
    w, channels = meta["_layout"]["widths"], meta["_layout"]["channels"]
    M = len(meta["follower_ids"])
    out = {"t": None}
    shapes = {"y": w["p"], "h_y": w["p"], "eta": w["n0"], "x": w["n"], "xhat": w["n"],
              "u": w["m"], "F": w["p"]}
    fol = {k: np.empty((K, M, n)) for k, n in shapes.items()}
    fol["follower_alt_m"] = np.empty((K, M))
    for topic, (idx, dtype) in channels.items():
        rec = np.frombuffer(b"".join(blobs[topic][:K]), dtype=dtype)
        if not np.array_equal(rec["k"], np.arange(K)):
            raise RecordingError(f"{file}: {topic} samples are not numbered 0..{K - 1}")
        if out["t"] is None:
            out["t"] = rec["t"].copy()
        elif not np.array_equal(rec["t"], out["t"]):
            raise RecordingError(f"{file}: {topic} sample times differ from the other channels'")
        A = len(idx)
        if topic == TOPIC_LEADERS:
            out["x0"] = _field(rec, "x0", K, A, w["n0"]).copy()
            out["y0"] = _field(rec, "y0", K, A, w["p"]).copy()
            out["leader_alt_m"] = _field(rec, "alt_m", K, A, 1).reshape(K, A).copy()
            continue
        for name, width in shapes.items():
            fol[name][:, idx] = _field(rec, "force" if name == "F" else name, K, A, width)
        fol["follower_alt_m"][:, idx] = _field(rec, "alt_m", K, A, 1).reshape(K, A)
    extra, wall = _run_info(meta, end)
    return RunData(
        mission=str(meta["mission"]), source=str(meta["source"]), safety=bool(meta["safety"]),
        follower_ids=[str(i) for i in meta["follower_ids"]],
        leader_ids=[str(j) for j in meta["leader_ids"]],
        follower_group=[str(g) for g in meta["follower_group"]],
        leader_group=[str(g) for g in meta["leader_group"]],
        t=out["t"], x0=out["x0"], y0=out["y0"], leader_alt_m=out["leader_alt_m"], **fol,
        pairs=np.array(meta["pairs"], dtype=int).reshape(-1, 2),
        D_CA_min=float(meta["D_CA_min_m"]), D_CM_max=float(meta["D_CM_max_m"]),
        wall_time_s=wall, extra=extra,
    )


def read_run(path: str | Path) -> RunData:
    """Read a recording as a :class:`RunData`.

    An incomplete recording (cut off, damaged, never closed) gives the samples read before
    the damage and a :class:`RecordingWarning` naming the file and the sample count; use
    :func:`read_recording` to get that as data instead.

    Raises
    ------
    RecordingError
        See :func:`read_recording`.
    """
    rec = read_recording(path)
    if not rec.complete:
        warnings.warn(rec.warning(), RecordingWarning, stacklevel=2)
    return rec.run
