"""Property-based fuzz of the mission and vehicle-profile loaders.

The shipped ``mission/atmospheric_monitoring.toml`` and ``vehicles/*.toml`` are mutated —
values replaced by random TOML values of other types, huge, tiny and non-finite numbers,
long strings, deep nesting, keys dropped, added or duplicated, lines dropped, random bytes
inserted — and each case is run through ``gfmav design`` in-process (and each profile through
:func:`gfmav.vehicle.load_vehicle`) under a per-case time limit. Whatever the input, the
result is exit status 0, or exit status 2 with one line ``gfmav: error: ...`` naming the file:
never a traceback, a warning, a hang or a huge allocation.

Deterministic (``derandomize=True``); ``GFMAV_FUZZ_EXAMPLES=N`` runs N cases per test instead
of the suite's default, and ``GFMAV_FUZZ_REPORT=FILE`` writes the outcomes to FILE.
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import os
import re
import shutil
import signal
import tomllib
import warnings
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gfmav.cli import main
from gfmav.errors import ConfigError
from gfmav.vehicle import load_vehicle
from tests.toml_dump import Raw, dump

ROOT = Path(__file__).resolve().parent.parent
MISSION_TEXT = (ROOT / "mission" / "atmospheric_monitoring.toml").read_text()
MISSION = tomllib.loads(MISSION_TEXT)
PROFILE_TEXTS = {p.stem: p.read_text() for p in sorted((ROOT / "vehicles").glob("*.toml"))}
PROFILES = {name: tomllib.loads(text) for name, text in PROFILE_TEXTS.items()}

EXAMPLES = int(os.environ.get("GFMAV_FUZZ_EXAMPLES", "200"))
"""Cases per test: the suite's 2 x 200 take ~40 s of a CI run's niced worker (2 x 500 took
94 s there); ``make fuzz`` runs 2 x 5000."""
CASE_LIMIT_S = 10.0
"""Longest a single case may take (the default mission designs in ~0.1 s)."""
MAX_LINE = 1000
"""Longest error line accepted as "one clear line"."""

FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], print_blob=True)

OUTCOMES: Counter = Counter()
SAMPLES: dict = {}
"""One error line per kind of violation, for the report."""


# ---------------------------------------------------------------------------- TOML out

def test_dump_round_trips_the_shipped_files():
    for doc in (MISSION, *PROFILES.values()):
        assert tomllib.loads(dump(doc)) == doc


# ---------------------------------------------------------------------------- values

def _all_keys(v, out: set) -> set:
    if isinstance(v, dict):
        for k, e in v.items():
            out.add(k)
            _all_keys(e, out)
    elif isinstance(v, list):
        for e in v:
            _all_keys(e, out)
    return out


KEYS = sorted(set().union(*(_all_keys(d, set()) for d in (MISSION, *PROFILES.values()))))

numbers = st.one_of(
    st.integers(-10**6, 10**6),
    st.sampled_from([0, 1, -1, 2, 4, 64, 65, 2**63, -2**63, 10**20, 10**400, -10**400, 10**4299]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 1.7976931348623157e308, 5e-324, 1e-300, math.nan, math.inf,
                     -math.inf, 1e300, 1e6, 1e6 + 1, 3600.0, 3600.5, 2 * math.pi, math.pi]),
)
strings = st.one_of(
    st.text(max_size=16),
    st.sampled_from([
        "", "t", "t**t", "sin(t)", "1/t", "log(t)", "sqrt(t - 1)", "exp(exp(t))", "t**-1", "1e999",
        "-" * 10_000 + "t", "+".join(["t"] * 50_000), "(" * 300 + "t" + ")" * 300, "a" * 100_000, "x" * 65,
        "__import__('os')", "1", "2", "9", "L1", "L2", "paper_leader", "paper_follower_a", "rover_velocity",
        "/etc/passwd", "/dev/zero", "../mission.toml", "mission.toml", "fuzzed", "nope", "rotating_polygon",
        "expressions", "none", "px4", "ardupilot", "stub", "rover", "multirotor", "velocity", "attitude",
        "acceleration", "group", "all", "edges", "a\nb", "\x00", "é", "-1", ".x",
    ]),
)
raws = st.one_of(
    st.builds(lambda d: Raw("[" * d + "]" * d), st.integers(1, 5000)),
    st.builds(lambda d: Raw("{ a = " * d + "1" + " }" * d), st.integers(1, 3000)),
    st.builds(lambda d: Raw("{ " + ".".join(["a"] * d) + " = 1 }"), st.integers(1, 3000)),
    st.sampled_from([Raw("1979-05-27T07:32:00Z"), Raw("1979-05-27"), Raw("07:32:00"), Raw("0x7fffffff"),
                     Raw("0o777"), Raw("0b1"), Raw("'''multi\nline'''"), Raw('"""a\\\n b"""')]),
)
matrices = st.one_of(
    st.fixed_dictionaries({"eye": numbers}),
    st.fixed_dictionaries({"eye": st.integers(-2, 100_000), "scale": numbers}),
    st.fixed_dictionaries({"kron_eye": st.integers(-1, 100_000),
                           "block": st.lists(st.lists(numbers, min_size=1, max_size=3), min_size=1, max_size=3)}),
    st.fixed_dictionaries({"zeros": st.lists(st.integers(-1, 100_000), max_size=3)}),
    st.fixed_dictionaries({"diag": st.lists(numbers, max_size=6)}),
    st.lists(st.lists(numbers, max_size=5), max_size=5),
    st.builds(lambda n: {"eye": n}, st.integers(1, 20)),
)
keys = st.one_of(st.sampled_from(KEYS), st.text(min_size=1, max_size=8))
values = st.recursive(
    st.one_of(numbers, strings, st.booleans()),
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(keys, inner, max_size=4)),
    max_leaves=10,
)
any_value = st.one_of(values, values, raws, matrices)
nasty_bytes = st.one_of(
    st.binary(min_size=1, max_size=8),
    st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80", b"\x00", b"\r", b"\x7f", b"[" * 2000, b"{" * 2000, b'"""',
                     b"'''", b"#", b"\\", b"=", b"\n[[groups]]\n", b"\n[safety]\n"]),
)


# ---------------------------------------------------------------------------- mutations

def paths(v, prefix=()) -> list[tuple]:
    """Every place in a document that holds a value."""
    out = []
    items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
    for k, e in items:
        out.append(prefix + (k,))
        out += paths(e, prefix + (k,))
    return out


def containers(v, prefix=()) -> list[tuple]:
    """Every table of a document (where a key can be added)."""
    out = [prefix] if isinstance(v, dict) else []
    items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
    for k, e in items:
        out += containers(e, prefix + (k,))
    return out


def at(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def mutate_doc(data, doc: dict) -> dict:
    """One to three value-level mutations of a parsed document: a number or a string replaced
    by another of its type, any value by any value (other types, huge, NaN, deep), a key
    dropped or added, two values swapped."""
    doc = copy.deepcopy(doc)
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        op = data.draw(st.sampled_from(["number", "number", "string", "replace", "replace", "drop", "add", "swap"]),
                       label="op")
        places = paths(doc)
        if not places:
            break
        # same type, other value: these reach the range checks and Algorithm 1
        same = {"number": (int, float), "string": (str,)}.get(op)
        typed = [p for p in places if same and isinstance(at(doc, p), same) and not isinstance(at(doc, p), bool)]
        if typed:
            path = data.draw(st.sampled_from(typed), label="path")
            at(doc, path[:-1])[path[-1]] = data.draw(numbers if op == "number" else strings, label="value")
        elif op in ("replace", "number", "string"):
            path = data.draw(st.sampled_from(places), label="path")
            at(doc, path[:-1])[path[-1]] = data.draw(any_value, label="value")
        elif op == "drop":
            path = data.draw(st.sampled_from(places), label="path")
            del at(doc, path[:-1])[path[-1]]
        elif op == "add":
            where = data.draw(st.sampled_from(containers(doc)), label="table")
            at(doc, where)[data.draw(keys, label="key")] = data.draw(any_value, label="value")
        else:  # put one value where another was: right types, wrong places
            a, b = (data.draw(st.sampled_from(places), label="path") for _ in range(2))
            if a[:len(b)] != b and b[:len(a)] != a:
                va, vb = at(doc, a), at(doc, b)
                at(doc, a[:-1])[a[-1]], at(doc, b[:-1])[b[-1]] = vb, va
    return doc


def mutate_text(data, text: str) -> bytes:
    """A text-level mutation: duplicate (a duplicated key), drop or swap lines, insert bytes,
    truncate, or grow the file past its limit."""
    ops = ["duplicate", "drop", "swap", "bytes", "bytes", "truncate", "grow"]
    op = data.draw(st.sampled_from(ops), label="text op")
    lines = text.splitlines(keepends=True)
    k = data.draw(st.integers(0, len(lines) - 1), label="line")
    if op == "duplicate":
        lines.insert(k, lines[k])
    elif op == "drop":
        del lines[k]
    elif op == "swap":
        j = data.draw(st.integers(0, len(lines) - 1), label="other line")
        lines[k], lines[j] = lines[j], lines[k]
    raw = "".join(lines).encode()
    if op == "bytes":
        i = data.draw(st.integers(0, len(raw)), label="offset")
        raw = raw[:i] + data.draw(nasty_bytes, label="bytes") + raw[i:]
    elif op == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw)), label="length")]
    elif op == "grow":
        raw += b"#" * (1 << 20) + b"\n"
    return raw


def mutated(data, doc: dict, text: str) -> bytes:
    if data.draw(st.integers(0, 3), label="level") == 0:
        return mutate_text(data, text)
    return dump(mutate_doc(data, doc)).encode()


# ---------------------------------------------------------------------------- running a case

class CaseTimeout(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: float):
    """Fail a case that runs longer than ``seconds`` (a hang), where SIGALRM exists."""
    if not hasattr(signal, "setitimer"):
        yield
        return

    def expired(signum, frame):
        raise CaseTimeout(f"case took longer than {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def run_design(mission: Path) -> tuple[int, str, str]:
    """``gfmav design MISSION`` in-process: (exit status, stdout, stderr). An exception that
    escapes ``main`` (a traceback on the command line) fails the case with that exception."""
    out, err = io.StringIO(), io.StringIO()
    with (time_limit(CASE_LIMIT_S), warnings.catch_warnings(record=True) as caught,
          contextlib.redirect_stdout(out), contextlib.redirect_stderr(err)):
        warnings.simplefilter("always")
        code = main(["design", str(mission)])
    assert not caught, f"warnings would print on stderr: {[str(w.message) for w in caught]}"
    return code, out.getvalue(), err.getvalue()


def check_outcome(kind: str, code: int, out: str, err: str, files: list[Path]) -> None:
    assert code in (0, 2), (code, err)
    if code == 0:
        assert out.startswith("mission ") and not err, (out[:200], err)
        OUTCOMES[kind, "exit 0"] += 1
        return
    assert not out, out[:200]
    lines = err.splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("gfmav: error: "), line
    assert "Traceback" not in line
    assert any(str(f) in line for f in files), f"names none of {files}: {line}"
    assert len(line) <= MAX_LINE, line[:300]
    OUTCOMES[kind, "exit 2"] += 1
    OUTCOMES[kind, "message: " + _category(line)] += 1
    SAMPLES.setdefault((kind, _category(line)), line)


def _category(line: str) -> str:
    """The kind of violation, for the report: the message with file, key and values stripped."""
    tail = line.split(": ")[-1]
    return re.sub(r"'[^']*'|\"[^\"]*\"|[-+]?\d[\w.+-]*", "#", tail)[:60]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    shutil.copytree(ROOT / "vehicles", folder / "vehicles")
    yield folder
    report = os.environ.get("GFMAV_FUZZ_REPORT")
    if report:
        with open(report, "w") as out:
            for key, n in sorted(OUTCOMES.items(), key=lambda kv: (kv[0][0], -kv[1])):
                print(f"{n:6d}  {key[0]}: {key[1]}", file=out)
            for line in SAMPLES.values():
                print(line.replace(str(folder), "<tmp>"), file=out)


# ---------------------------------------------------------------------------- the fuzz

@FUZZ
@given(data=st.data())
def test_mutated_mission_never_crashes(workdir, data):
    path = workdir / "mission.toml"
    path.write_bytes(mutated(data, MISSION, MISSION_TEXT))
    code, out, err = run_design(path)
    check_outcome("mission", code, out, err, [path])


LEADER = 'id = "L1"\ngroup = "1"\nx0 = [50.0, -1.0, 1.0, 50.0]\naltitude_m = 20.0\nvehicle = "paper_leader"'
FOLLOWER = 'id = "1"\ngroup = "1"\nvehicle = "paper_follower_a"'


@FUZZ
@given(data=st.data())
def test_mutated_profile_never_crashes(workdir, data):
    name = data.draw(st.sampled_from(sorted(PROFILES)), label="profile")
    profile = workdir / "vehicles" / "fuzzed.toml"
    profile.write_bytes(mutated(data, PROFILES[name], PROFILE_TEXTS[name]))
    # the profile flown by a leader or by a follower of the paper's mission
    role = data.draw(st.sampled_from([LEADER, FOLLOWER]), label="role")
    mission = workdir / "profile_mission.toml"
    text = MISSION_TEXT.replace(role, role.replace(role.split('"')[-2], "fuzzed"), 1)
    assert text != MISSION_TEXT
    mission.write_text(text)

    with time_limit(CASE_LIMIT_S):
        try:
            load_vehicle(profile)
            OUTCOMES["profile loader", "loaded"] += 1
        except ConfigError as e:
            assert str(profile) in str(e) and "\n" not in str(e) and len(str(e)) <= MAX_LINE, str(e)[:300]
            OUTCOMES["profile loader", "ConfigError"] += 1
    code, out, err = run_design(mission)
    check_outcome("profile", code, out, err, [mission, profile])
