"""Run recordings: one MCAP file per run, offline or live, that Foxglove and PlotJuggler open.

Every run — ``gfmav simulate``, ``gfmav run``, ``gfmav demo`` — is stored the same way, so
``gfmav report`` reads them all with the same code. A run folder holds the file as
``DIR/run.mcap`` (:data:`RUN_FILE`).

Format ``gfmav.run`` version 1
------------------------------
An `MCAP <https://mcap.dev>`_ file. Every channel has ``message_encoding = "json"`` and a
schema with ``encoding = "jsonschema"`` (:data:`SCHEMAS`), so any MCAP tool decodes it
without gfmav. The header's ``library`` field starts with ``gfmav/``. Chunks are
zstd-compressed, at most :data:`CHUNK_SIZE` bytes before compression; a live recorder
also closes one at least every :data:`FLUSH_PERIOD_S` of mission time, so a recorder that
is killed leaves a file whose complete chunks can still be read. Messages appear in sample
order: every follower, then every leader, of sample ``k`` before sample ``k + 1``.

``log_time`` and ``publish_time`` of every message are the mission time in nanoseconds
(``max(0, round(t · 1e9))``); the exact float is in the payload's ``t``.

``/gfmav/meta`` — one message, first in the file (schema ``gfmav.RunMeta``):

    ``format`` (``"gfmav.run"``), ``version`` (1), ``mission`` (name), ``source``
    (``simulate`` / ``run`` / ``demo``), ``safety`` (true: law (21), false: law (5)),
    ``follower_ids``, ``follower_group`` (group id of each follower), ``leader_ids``,
    ``leader_group``, ``pairs`` (follower index pairs ``[i, j]`` that carry potential
    fields, indices into ``follower_ids``), ``D_CA_min_m``, ``D_CM_max_m`` (the safe band),
    ``extra`` (free-form run information).

``/gfmav/follower/<id>`` — one message per sample and follower (schema ``gfmav.FollowerSample``):

    ``k`` sample index (0, 1, ...), ``t`` mission time [s], ``y`` output = horizontal
    position ``[north, east]`` [m], ``h_y`` output formation offset ``C0 h_i`` [m],
    ``eta`` leader-observer state ``η̂_i`` (leader state order ``[p_x, v_x, p_y, v_y]``,
    m and m/s), ``x`` follower state, ``xhat`` state-observer state ``x̂_i`` (both in the
    vehicle profile's state order; padded with null to the widest follower), ``u`` control
    input of the law before any bound (the profile's input meaning, e.g. m/s for a velocity
    setpoint; null-padded), ``F`` potential-field force sum ``F_i``, ``alt_m`` altitude [m].

``/gfmav/leader/<id>`` — one message per sample and leader (schema ``gfmav.LeaderSample``):

    ``k``, ``t`` as above, ``x0`` leader state, ``y0`` leader output [m], ``alt_m`` [m].

``/gfmav/end`` — one message when the recorder is closed (schema ``gfmav.RunEnd``):

    ``samples`` (count written), ``wall_time_s`` (wall-clock duration of the run [s]),
    ``extra`` (merged over the meta's ``extra``: loop statistics known only at the end).

JSON has no NaN or infinity: NaN (padding, missing values) is written as ``null``, ±∞ as
the strings ``"inf"`` / ``"-inf"``. Every other number is a float written with Python's
``repr``, so a run read back is bit-for-bit the run written.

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
from mcap.writer import Writer

from gfmav import __version__
from gfmav.errors import RecordingError
from gfmav.run import RunData

__all__ = [
    "FORMAT", "VERSION", "RUN_FILE", "FLUSH_PERIOD_S", "SCHEMAS", "RunMeta", "RunRecorder",
    "Recording", "RecordingWarning", "write_run", "read_run", "read_recording",
    "find_recording", "CHUNK_SIZE",
]

FORMAT = "gfmav.run"
VERSION = 1
RUN_FILE = "run.mcap"
"""Name of the recording inside a run folder."""
FLUSH_PERIOD_S = 0.5
"""Mission time between two chunk flushes of a :class:`RunRecorder`: what a kill can lose."""
CHUNK_SIZE = 256 * 1024
"""Upper bound on an (uncompressed) chunk, whatever the flush period."""

_LIBRARY = f"gfmav/{__version__}"
TOPIC_META = "/gfmav/meta"
TOPIC_END = "/gfmav/end"
TOPIC_FOLLOWER = "/gfmav/follower/"
TOPIC_LEADER = "/gfmav/leader/"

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

    @classmethod
    def from_run(cls, run: RunData) -> RunMeta:
        return cls(mission=run.mission, source=run.source, safety=run.safety,
                   follower_ids=list(run.follower_ids), leader_ids=list(run.leader_ids),
                   follower_group=list(run.follower_group),
                   leader_group=list(run.leader_group), pairs=np.asarray(run.pairs),
                   D_CA_min=run.D_CA_min, D_CM_max=run.D_CM_max, extra=dict(run.extra))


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


class RunRecorder:
    """Streaming writer of a recording: one :meth:`add_sample` per sample, then :meth:`close`.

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
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size)
            self._writer.start(profile="", library=f"{_LIBRARY}; mcap-python")
            sid = {name: self._writer.register_schema(name, "jsonschema", _dumps(s))
                   for name, s in SCHEMAS.items()}
            ch = self._writer.register_channel

            def channel(topic: str, schema: str) -> int:
                return ch(topic, "json", sid[schema])

            self._ch_meta = channel(TOPIC_META, "gfmav.RunMeta")
            self._ch_f = [channel(TOPIC_FOLLOWER + i, "gfmav.FollowerSample")
                          for i in meta.follower_ids]
            self._ch_l = [channel(TOPIC_LEADER + i, "gfmav.LeaderSample")
                          for i in meta.leader_ids]
            self._ch_end = channel(TOPIC_END, "gfmav.RunEnd")
            pairs = np.asarray(meta.pairs, dtype=int).reshape(-1, 2)
            self._writer.add_message(self._ch_meta, 0, _dumps({
                "format": FORMAT, "version": VERSION, "mission": meta.mission,
                "source": meta.source, "safety": bool(meta.safety),
                "follower_ids": list(meta.follower_ids),
                "follower_group": list(meta.follower_group),
                "leader_ids": list(meta.leader_ids), "leader_group": list(meta.leader_group),
                "pairs": pairs.tolist(), "D_CA_min_m": float(meta.D_CA_min),
                "D_CM_max_m": float(meta.D_CM_max), "extra": _clean_extra(meta.extra),
            }), 0)
            # The run description gets a chunk of its own: a file cut anywhere after it is
            # still recognisable as this run.
            self._writer.flush()
        except BaseException:
            self._file.close()
            raise

    def add_sample(self, t: float, *, y, h_y, eta, x, xhat, u, F, follower_alt_m,
                   x0, y0, leader_alt_m) -> None:
        """Append one sample of every agent.

        Follower arrays have one row per follower in ``meta.follower_ids`` order: ``y``,
        ``h_y``, ``F`` (M, p), ``eta`` (M, n0), ``x``, ``xhat`` (M, n_max), ``u`` (M, m_max)
        — or, for ``x``, ``xhat`` and ``u``, a list of per-follower vectors of their own
        sizes —, ``follower_alt_m`` (M,). Leader arrays: ``x0`` (N, n0), ``y0`` (N, p),
        ``leader_alt_m`` (N,). NaN is allowed anywhere (recorded as null).
        """
        if self._closed:
            raise ValueError(f"{self.path}: recorder is closed")
        t = float(t)
        k, ns = self.samples, _ns(t)
        w = self._writer
        for i, ch in enumerate(self._ch_f):
            w.add_message(ch, ns, _dumps({
                "k": k, "t": t, "y": _vec(y[i]), "h_y": _vec(h_y[i]), "eta": _vec(eta[i]),
                "x": _vec(x[i]), "xhat": _vec(xhat[i]), "u": _vec(u[i]), "F": _vec(F[i]),
                "alt_m": _num(float(follower_alt_m[i]))}), ns)
        for j, ch in enumerate(self._ch_l):
            w.add_message(ch, ns, _dumps({
                "k": k, "t": t, "x0": _vec(x0[j]), "y0": _vec(y0[j]),
                "alt_m": _num(float(leader_alt_m[j]))}), ns)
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
        for k in range(len(run.t)):
            rec.add_sample(run.t[k], y=run.y[k], h_y=run.h_y[k], eta=run.eta[k], x=run.x[k],
                           xhat=run.xhat[k], u=run.u[k], F=run.F[k],
                           follower_alt_m=run.follower_alt_m[k], x0=run.x0[k], y0=run.y0[k],
                           leader_alt_m=run.leader_alt_m[k])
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
        if meta.get("version") != VERSION:
            raise RecordingError(f"{file}: {FORMAT} version {meta.get('version')!r} is not "
                                 f"supported (this gfmav reads version {VERSION})")
        for key in ("mission", "source", "safety", "follower_ids", "follower_group",
                    "leader_ids", "leader_group", "pairs", "D_CA_min_m", "D_CM_max_m"):
            if key not in meta:
                raise RecordingError(f"{file}: {TOPIC_META} has no field {key!r}")
        return meta
    except ValueError as exc:
        if isinstance(exc, RecordingError):
            raise
        raise RecordingError(f"{file}: {TOPIC_META} is not valid JSON ({exc})") from None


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
                    elif meta is None:
                        continue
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

    extra = dict(meta.get("extra") or {})
    wall = 0.0
    if isinstance(end, dict):
        extra.update(end.get("extra") or {})
        wall = float(end.get("wall_time_s") or 0.0)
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
