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

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gfmav.mcap_blocks import BlockWriter
from gfmav.record_read import (
    Recording,
    RecordingWarning,
    find_recording,
    read_recording,
    read_run,
)
from gfmav.record_schema import (
    _LIBRARY,
    FORMAT,
    READ_VERSIONS,
    ROS2_SCHEMAS,
    RUN_FILE,
    SCHEMAS,
    TOPIC_END,
    TOPIC_FOLLOWER,
    TOPIC_GROUP,
    TOPIC_LEADER,
    TOPIC_LEADERS,
    TOPIC_META,
    VERSION,
    _cdr_records,
    _clean_extra,
    _dumps,
    _ns,
    cdr_dtype,
)
from gfmav.run import RunData

__all__ = [
    "FORMAT", "VERSION", "RUN_FILE", "FLUSH_PERIOD_S", "SCHEMAS", "RunMeta", "RunRecorder",
    "Recording", "RecordingWarning", "write_run", "read_run", "read_recording",
    "find_recording", "CHUNK_SIZE", "READ_VERSIONS", "ROS2_SCHEMAS", "cdr_dtype", "TOPIC_META",
    "TOPIC_END", "TOPIC_FOLLOWER", "TOPIC_LEADER", "TOPIC_GROUP", "TOPIC_LEADERS",
]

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
