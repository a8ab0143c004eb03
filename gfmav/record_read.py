"""Reading a run recording back (the format: :mod:`gfmav.record`): linearly, record by
record, up to the first damage, as a :class:`Recording` (:func:`read_recording`) or a
:class:`~gfmav.run.RunData` (:func:`read_run`, with a :class:`RecordingWarning` when the file
is incomplete); version 1 files too.

Imports the mcap package's reader, :mod:`gfmav.record_schema`, :mod:`gfmav.run` and
:mod:`gfmav.errors`, not the writer: :mod:`gfmav.record` imports it.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.exceptions import RecordLengthLimitExceeded
from mcap.records import Channel, Footer, Header, Message
from mcap.stream_reader import StreamReader

from gfmav.errors import RecordingError
from gfmav.record_schema import (
    FORMAT,
    READ_VERSIONS,
    RUN_FILE,
    TOPIC_END,
    TOPIC_FOLLOWER,
    TOPIC_LEADER,
    TOPIC_LEADERS,
    TOPIC_META,
    _unnum,
    cdr_dtype,
)
from gfmav.run import RunData


class RecordingWarning(UserWarning):
    """A recording was cut off or damaged; only the samples before the damage were read."""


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
