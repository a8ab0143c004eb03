import dataclasses
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from gfmav.errors import RecordingError
from gfmav.record import (
    RUN_FILE,
    RecordingWarning,
    RunMeta,
    RunRecorder,
    find_recording,
    read_recording,
    read_run,
    write_run,
)

ARRAYS = ["t", "y", "h_y", "x0", "y0", "eta", "x", "xhat", "u", "F", "follower_alt_m",
          "leader_alt_m", "pairs"]


@pytest.fixture(scope="module")
def run(mission, paper_design):
    from gfmav.sim import simulate

    return simulate(mission, paper_design, safety=True, t_end=10)


@pytest.fixture(scope="module")
def padded_run(run):
    """The run with a follower of a smaller state and input (NaN padding), a missing
    value and infinities, as a heterogeneous or live run may hold."""
    T, M = len(run.t), run.M
    x = np.concatenate([run.x, np.full((T, M, 1), np.nan)], axis=2)
    xhat = np.concatenate([run.xhat, np.full((T, M, 1), np.nan)], axis=2)
    x[:, 0, 4] = xhat[:, 0, 4] = np.linspace(-1.0, 1.0, T)  # follower 0 has n = 5
    u = run.u.copy()
    u[:, 3, 1] = np.nan  # follower 3 has m = 1
    y = run.y.copy()
    y[7, 2, 0] = np.nan
    F = run.F.copy()
    F[5, 1] = [np.inf, -np.inf]
    return dataclasses.replace(run, x=x, xhat=xhat, u=u, y=y, F=F,
                               extra={**run.extra, "note": "padded", "nested": {"a": [1, 2]}})


@pytest.fixture(scope="module")
def recorded(run, tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / RUN_FILE
    write_run(run, path)
    return path


def assert_same(a, b, prefix: int | None = None):
    for name in ARRAYS:
        va, vb = getattr(a, name), getattr(b, name)
        if prefix is not None and name != "pairs":
            va = va[:prefix]
        assert va.shape == vb.shape, name
        assert va.dtype == vb.dtype, name
        assert np.array_equal(va, vb, equal_nan=True), name
    for name in ["mission", "source", "safety", "follower_ids", "leader_ids",
                 "follower_group", "leader_group", "D_CA_min", "D_CM_max"]:
        assert getattr(a, name) == getattr(b, name), name


def test_round_trip_is_exact(run, recorded):
    rec = read_recording(recorded)
    assert rec.complete and rec.problem is None and rec.warning() is None
    assert_same(run, rec.run)
    assert rec.run.wall_time_s == run.wall_time_s
    assert rec.run.extra == run.extra


def test_round_trip_keeps_nan_padding_and_infinities(padded_run, tmp_path):
    back = read_run(write_run(padded_run, tmp_path / "p.mcap"))
    assert_same(padded_run, back)
    assert np.isnan(back.x[:, 1:, 4]).all() and not np.isnan(back.x[:, 0, 4]).any()
    assert np.isnan(back.u[:, 3, 1]).all()
    assert back.F[5, 1, 0] == np.inf and back.F[5, 1, 1] == -np.inf
    assert back.extra == padded_run.extra


def test_recording_is_plain_mcap_with_typed_ros2_messages(recorded, run):
    """Any MCAP tool decodes the samples: the ROS 2 decoder of mcap-ros2-support (what
    Foxglove and PlotJuggler implement) reads every group message from its schema alone."""
    from mcap_ros2.decoder import DecoderFactory

    with open(recorded, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        groups = sorted(set(run.follower_group))
        assert set(topics) == {"/gfmav/meta", "/gfmav/end", "/gfmav/leaders",
                               *(f"/gfmav/group/{g}" for g in groups)}
        assert topics["/gfmav/meta"].message_encoding == "json"
        assert topics["/gfmav/leaders"].message_encoding == "cdr"
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas == {"gfmav.RunMeta": "jsonschema", "gfmav.RunEnd": "jsonschema",
                           "gfmav/msg/GroupSample": "ros2msg",
                           "gfmav/msg/LeaderSample": "ros2msg"}
        g = groups[0]
        idx = [i for i, gg in enumerate(run.follower_group) if gg == g]
        n = 0
        for _, _channel, msg, dec in reader.iter_decoded_messages(topics=[f"/gfmav/group/{g}"]):
            k = dec.k
            assert k == n and msg.log_time == round(run.t[k] * 1e9) and dec.t == run.t[k]
            assert np.array_equal(np.reshape(dec.y, (len(idx), -1)), run.y[k, idx])
            assert np.array_equal(np.reshape(dec.force, (len(idx), -1)), run.F[k, idx])
            assert np.array_equal(dec.alt_m, run.follower_alt_m[k, idx])
            n += 1
        assert n == len(run.t)
        for _, _channel, _msg, dec in reader.iter_decoded_messages(topics=["/gfmav/leaders"]):
            assert np.array_equal(np.reshape(dec.x0, run.x0.shape[1:]), run.x0[dec.k])


def test_version_1_recordings_still_read():
    """A JSON recording written by gfmav before the typed format (tests/data/run-v1.mcap,
    with its arrays saved beside it) reads back bit for bit."""
    data = Path(__file__).parent / "data"
    rec = read_recording(data / "run-v1.mcap")
    ref = np.load(data / "run-v1.npz")
    assert rec.complete
    for name in ARRAYS:
        assert np.array_equal(getattr(rec.run, name), ref[name], equal_nan=True), name
    assert rec.run.extra["note"] == "version 1" and rec.run.F[5, 1, 0] == np.inf


def test_a_large_group_round_trips_with_fixed_size_messages(tmp_path):
    """200 followers in two groups with NaN padding: messages of one channel all have the
    layout's size, and the run reads back exactly."""
    rng = np.random.default_rng(7)
    T, M, N = 30, 200, 2
    r = dict(t=np.arange(T) * 0.02, y=rng.normal(size=(T, M, 2)), h_y=rng.normal(size=(T, M, 2)),
             x0=rng.normal(size=(T, N, 4)), y0=rng.normal(size=(T, N, 2)),
             eta=rng.normal(size=(T, M, 4)), x=rng.normal(size=(T, M, 5)),
             xhat=rng.normal(size=(T, M, 5)), u=rng.normal(size=(T, M, 2)),
             F=rng.normal(size=(T, M, 2)), follower_alt_m=rng.normal(size=(T, M)),
             leader_alt_m=rng.normal(size=(T, N)))
    r["x"][:, ::3, 4] = np.nan
    from gfmav.run import RunData

    run = RunData(mission="big", source="simulate", safety=True,
                  follower_ids=[f"F{i}" for i in range(M)], leader_ids=["L1", "L2"],
                  follower_group=["1" if i % 2 else "2" for i in range(M)],
                  leader_group=["1", "2"], pairs=np.array([[0, 2], [1, 3]]), D_CA_min=1.0,
                  D_CM_max=50.0, **r)
    back = read_run(write_run(run, tmp_path / "big.mcap"))
    assert_same(run, back)


def test_find_recording_resolves_a_run_folder(recorded):
    assert find_recording(recorded.parent) == recorded
    assert find_recording(recorded) == recorded


def _cut_offsets(size):
    return sorted({*range(0, 400, 37), *np.linspace(400, size - 1, 25).astype(int), size - 1})


def test_truncated_file_gives_the_prefix_with_a_warning(run, tmp_path):
    # small chunks, as a live recorder flushes them: most cuts leave samples to read
    recorded = tmp_path / "chunked.mcap"
    with RunRecorder(recorded, RunMeta.from_run(run), chunk_size=16 * 1024) as rec:
        _feed(rec, run, len(run.t))
    data = recorded.read_bytes()
    recovered = 0
    for off in _cut_offsets(len(data)):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:off])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                back = read_run(cut)
            except RecordingError as exc:
                assert "cut.mcap" in str(exc) and "\n" not in str(exc)
                assert off < len(data) // 2  # only a cut before the first sample chunk
                continue
        assert [w.category for w in caught] == [RecordingWarning]
        msg = str(caught[0].message)
        assert "cut.mcap" in msg and f"read the first {len(back.t)} samples" in msg
        assert "\n" not in msg
        recovered += 1
        assert len(back.t) <= len(run.t)
        assert_same(run, back, prefix=len(back.t))
    assert recovered >= 20
    cut.write_bytes(data[: len(data) // 2])
    rec = read_recording(cut)
    assert not rec.complete and 0 < rec.samples < len(run.t)
    assert "ends inside a record" in rec.problem


def test_corrupt_bytes_give_the_prefix_before_the_damage(run, recorded, tmp_path):
    data = bytearray(recorded.read_bytes())
    pos = int(len(data) * 0.6)
    data[pos:pos + 16] = bytes(16)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.warns(RecordingWarning, match="bad.mcap"):
        back = read_run(bad)
    assert 0 < len(back.t) < len(run.t)
    assert_same(run, back, prefix=len(back.t))


@pytest.mark.parametrize("content", [b"", b"hello", os.urandom(4096),
                                     b"\x89MCAP0\r\n" + os.urandom(300)])
def test_garbage_is_not_a_recording(tmp_path, content):
    p = tmp_path / "junk.mcap"
    p.write_bytes(content)
    with pytest.raises(RecordingError, match="junk.mcap") as err:
        read_run(p)
    assert "\n" not in str(err.value)


def test_other_mcap_is_not_a_gfmav_recording(tmp_path):
    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b'{"type":"object"}')
        ch = w.register_channel("/other", "json", sid)
        w.add_message(ch, 0, b'{"a":1}', 0)
        w.finish()
    with pytest.raises(RecordingError, match=r"other\.mcap: not a gfmav recording"):
        read_run(p)


def test_missing_file_and_folder_without_recording(tmp_path):
    with pytest.raises(RecordingError, match="no recording"):
        read_run(tmp_path)
    with pytest.raises(RecordingError, match="nothing-here"):
        read_run(tmp_path / "nothing-here.mcap")


def _feed(rec: RunRecorder, run, n: int):
    for k in range(n):
        rec.add_sample(run.t[k], y=run.y[k], h_y=run.h_y[k], eta=run.eta[k], x=run.x[k],
                       xhat=run.xhat[k], u=run.u[k], F=run.F[k],
                       follower_alt_m=run.follower_alt_m[k], x0=run.x0[k], y0=run.y0[k],
                       leader_alt_m=run.leader_alt_m[k])


def test_streaming_recorder_left_open_is_readable(run, tmp_path):
    path = tmp_path / "live.mcap"
    # chunks far larger than the run: only the periodic flush puts samples on disk
    rec = RunRecorder(path, RunMeta.from_run(run), flush_period_s=0.5, chunk_size=1 << 30)
    try:
        _feed(rec, run, 300)  # 6 s at 50 Hz; the last flush was at t = 5.5 s
        snapshot = tmp_path / "snapshot.mcap"
        shutil.copy(path, snapshot)  # what a kill at this instant leaves on disk
    finally:
        rec.close()
    with pytest.warns(RecordingWarning, match="snapshot.mcap"):
        back = read_run(snapshot)
    assert 270 <= len(back.t) < 300
    assert_same(run, back, prefix=len(back.t))
    full = read_recording(path)
    assert full.complete and full.samples == 300


def test_streaming_recorder_killed_by_the_os(run, tmp_path):
    path = tmp_path / "killed.mcap"
    code = f"""
import os, numpy as np
from gfmav.record import RunMeta, RunRecorder
M, N = {run.M}, {len(run.leader_ids)}
rec = RunRecorder({str(path)!r}, RunMeta(
    mission="m", source="run", safety=True, follower_ids=[str(i) for i in range(M)],
    leader_ids=["L" + str(j) for j in range(N)], follower_group=["1"] * M,
    leader_group=["1"] * N, pairs=np.zeros((0, 2), int), D_CA_min=0.65, D_CM_max=55.0),
    flush_period_s=0.2)
for k in range(100):
    z = np.full((M, 2), float(k))
    rec.add_sample(k * 0.02, y=z, h_y=z, eta=np.zeros((M, 4)), x=[np.zeros(4)] * (M - 1)
                   + [np.zeros(3)], xhat=np.zeros((M, 4)), u=z, F=z,
                   follower_alt_m=np.full(M, 30.0), x0=np.zeros((N, 4)), y0=np.zeros((N, 2)),
                   leader_alt_m=np.full(N, 20.0))
os._exit(9)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert proc.returncode == 9, proc.stderr.decode()
    rec = read_recording(path)
    assert not rec.complete
    assert "never closed" in rec.problem
    assert 80 <= rec.samples < 100
    assert np.array_equal(rec.run.y[:, 0, 0], np.arange(rec.samples, dtype=float))
    assert rec.run.x.shape[2] == 4 and np.isnan(rec.run.x[:, -1, 3]).all()


def test_recorder_closes_the_file_when_the_block_raises(run, tmp_path):
    path = tmp_path / "r.mcap"
    with pytest.raises(KeyError), RunRecorder(path, RunMeta.from_run(run)) as rec:
        _feed(rec, run, 20)
        raise KeyError("boom")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = read_run(path)
    assert len(back.t) == 20


def test_recorder_refuses_samples_after_close(run, tmp_path):
    rec = RunRecorder(tmp_path / "r.mcap", RunMeta.from_run(run))
    rec.close()
    rec.close()
    with pytest.raises(ValueError, match="closed"):
        _feed(rec, run, 1)


def test_metrics_of_a_run_whose_final_window_is_empty_are_null_with_a_reason():
    import warnings

    import numpy as np

    from gfmav.core.design import design
    from gfmav.metrics import metrics
    from gfmav.mission import load_mission
    from gfmav.sim import simulate

    m = load_mission(None)
    run = simulate(m, design(m.problem()), safety=True, t_end=6.0)
    last = run.t >= run.t[-1] - 5.0
    for name in ("y", "eta", "xhat"):
        getattr(run, name)[last] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no All-NaN RuntimeWarning
        s = metrics(run)
    json.dumps(s, allow_nan=False)  # never NaN in JSON
    assert s["final_tracking_error_max"] is None
    assert "final_tracking_error_max" in s["missing"] and "degraded" in s["missing"]["final_tracking_error_max"]


@pytest.mark.parametrize("chunk_size", [1, 700, 5000, 1 << 20])
def test_the_block_writer_writes_the_bytes_mcap_writer_writes(tmp_path, chunk_size):
    """``gfmav.mcap_blocks.BlockWriter`` builds message records as arrays; fed the same
    schemas, channels, messages and flushes as ``mcap.Writer``, it must write the same file,
    byte for byte: chunks closed after the same message (here also in the middle of a block's
    row, and with a chunk per message), the same indexes, statistics and summary."""
    from gfmav.mcap_blocks import BlockWriter

    rng = np.random.default_rng(3)
    sizes = [40, 0, 333, 8]             # one channel's messages are empty
    plan = [("block", 5), ("message", 1), ("block", 1), ("flush", 0), ("flush", 0),
            ("block", 37), ("message", 2), ("block", 3)]
    ours, theirs = tmp_path / "ours.mcap", tmp_path / "theirs.mcap"
    with open(ours, "wb") as fo, open(theirs, "wb") as ft:
        a, b = BlockWriter(fo, chunk_size=chunk_size), Writer(ft, chunk_size=chunk_size)
        for w in (a, b):
            w.start(profile="ros2", library="test")
        for w in (a, b):
            sid = w.register_schema("s", "ros2msg", b"float64 v")
            chans = [w.register_channel(f"/c{c}", "cdr", sid) for c in range(len(sizes))]
        t, k = 10, 0
        for what, n in plan:
            if what == "flush":
                a.flush(), b.flush()
                continue
            if what == "message":
                data = rng.integers(0, 256, 17, dtype=np.uint8).tobytes()
                a.add_message(chans[n], t, data, t + 1, sequence=k)
                b.add_message(chans[n], t, data, t + 1, sequence=k)
                t, k = t + 3, k + 1
                continue
            data = [rng.integers(0, 256, (n, s), dtype=np.uint8) for s in sizes]
            times = t + 7 * np.arange(n)
            a.add_block(chans, data, times, times + 1, k + np.arange(n))
            for r in range(n):
                for c, ch in enumerate(chans):
                    b.add_message(ch, int(times[r]), data[c][r].tobytes(), int(times[r]) + 1,
                                  sequence=k + r)
            t, k = t + 7 * n, k + n
        a.finish(), b.finish()
    assert ours.read_bytes() == theirs.read_bytes()
    with open(ours, "rb") as f:
        read = list(make_reader(f).iter_messages())
    assert len(read) == 46 * len(sizes) + 2


@pytest.mark.parametrize("slab", [7, 10_000])
def test_samples_added_at_once_are_the_file_of_samples_added_one_by_one(run, tmp_path,
                                                                        monkeypatch, slab):
    """``add_samples`` writes many samples in slabs, each ending where a live recorder's
    periodic flush falls: the file is the one that ``add_sample`` per sample writes, chunk
    boundaries and all (slabs of 7 samples and of the whole run; a flush every 0.5 s, chunks
    of at most 20 kB)."""
    import gfmav.record as record

    monkeypatch.setattr(record, "SLAB_SAMPLES", slab)
    monkeypatch.setattr(record, "SLAB_BYTES", 0)
    paths = tmp_path / "at_once.mcap", tmp_path / "one_by_one.mcap"
    n = 300
    for path in paths:
        rec = RunRecorder(path, RunMeta.from_run(run), flush_period_s=0.5, chunk_size=20_000)
        if path == paths[0]:
            rec.add_samples(run.t[:n], y=run.y[:n], h_y=run.h_y[:n], eta=run.eta[:n],
                            x=run.x[:n], xhat=run.xhat[:n], u=run.u[:n], F=run.F[:n],
                            follower_alt_m=run.follower_alt_m[:n], x0=run.x0[:n],
                            y0=run.y0[:n], leader_alt_m=run.leader_alt_m[:n])
        else:
            _feed(rec, run, n)
        rec.close(wall_time_s=1.0)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert_same(run, read_run(paths[0]), prefix=n)
