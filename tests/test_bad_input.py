"""Every bad input of the core issue gets one line naming the file/key/agent, exit status 2,
and no traceback; and every crash, hang and silent acceptance a mutation fuzz of the mission
and profile files once found (see tests/test_fuzz_files.py) stays fixed."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from gfmav.cli import main

FOLLOWER_1 = 'id = "1"\ngroup = "1"\nvehicle = "paper_follower_a"\nx0 = [-16.053, 0.140, -1.637, -0.129]'


def vehicle(A, B="{ kron_eye = 2, block = [[0], [1]] }", C="{ kron_eye = 2, block = [[1, 0]] }",
            extra=""):
    return f'input = "acceleration"\n[model]\nA = {A}\nB = {B}\nC = {C}\n{extra}'


def use_vehicle(name):
    return {FOLLOWER_1: FOLLOWER_1.replace("paper_follower_a", name)}


HUGE = "1" + "0" * 400  # 10**400: an integer TOML reads exactly and float() cannot hold
POLYGON_1 = 'formation = { kind = "rotating_polygon", radius_m = 15.0, phase_step_rad = 1.5707963267948966 }'
LEADER_1 = 'id = "L1"\ngroup = "1"\nx0 = [50.0, -1.0, 1.0, 50.0]\naltitude_m = 20.0\nvehicle = "paper_leader"'


def expression(h0):
    """Group 1 on expressions, follower 1's first component ``h0`` (it is checked first)."""
    return dict(replace={POLYGON_1: 'formation = { kind = "expressions" }',
                         FOLLOWER_1: FOLLOWER_1 + f'\nh = ["{h0}", "0", "0", "0"]'})


def huge(old, key):
    return dict(replace={old: old.split("=")[0] + "= " + HUGE}), [key, "must be", "an integer of 401 digits"]


def balanced(leaves):
    terms = ["t"] * leaves
    while len(terms) > 1:
        terms = [f"({a}+{b})" for a, b in zip(terms[::2], terms[1::2], strict=True)]
    return terms[0]


CASES = {
    "malformed_toml": (dict(append="\nthis is = = not toml\n"), ["mission.toml", "malformed TOML"]),
    "unknown_top_key": (dict(append='\ncolour = "red"\n'), ["mission.toml", "colour", "unknown key"]),
    "unknown_follower_key": (
        dict(replace={FOLLOWER_1: FOLLOWER_1 + '\nspeed = 3'}), ["followers[0].speed", "unknown key"]),
    "wrong_matrix_shape": (
        dict(replace={FOLLOWER_1: FOLLOWER_1 + "\nK1 = [[1.0, 2.0]]"}), ["followers[0].K1", "shape 2x4"]),
    "wrong_x0_length": (
        dict(replace={"x0 = [-16.053, 0.140, -1.637, -0.129]": "x0 = [1.0, 2.0]"}),
        ["followers[0].x0", "expected 4 numbers"]),
    "rank_B": (dict(replace=use_vehicle("badrank"), vehicles={"badrank": vehicle(
        "{ kron_eye = 2, block = [[0, 1], [-3, -3]] }", B="[[0, 0], [1, 1], [0, 0], [0, 0]]")}),
        ["badrank.toml", "rank B = 1 < m = 2"]),
    "not_stabilizable": (dict(replace=use_vehicle("nostab"), vehicles={"nostab": vehicle(
        "{ kron_eye = 2, block = [[1, 0], [0, -1]] }")}), ["follower 1", "not stabilizable"]),
    "not_detectable": (dict(replace=use_vehicle("nodet"), vehicles={"nodet": vehicle(
        "{ kron_eye = 2, block = [[-1, 0], [0, 1]] }")}), ["follower 1", "not detectable"]),
    "regulator_unsolvable": (dict(replace={FOLLOWER_1: FOLLOWER_1.replace("paper_follower_a", "zeros").replace(
        "x0 = [-16.053, 0.140, -1.637, -0.129]", "x0 = [-16.053, 0.140, 0, -1.637, -0.129, 0]")},
        vehicles={"zeros": vehicle(
        # y = x1 + x3 on a triple integrator: transmission zeros at ±i, the leader's modes
        "{ kron_eye = 2, block = [[0, 1, 0], [0, 0, 1], [0, 0, 0]] }",
        B="{ kron_eye = 2, block = [[0], [0], [1]] }", C="{ kron_eye = 2, block = [[1, 0, 1]] }")}),
        ["follower 1", "regulator equations (4)", "Assumption 1"]),
    "formation_infeasible": (dict(replace={
        'formation = { kind = "rotating_polygon", radius_m = 15.0, phase_step_rad = 1.5707963267948966 }':
        'formation = { kind = "expressions" }',
        FOLLOWER_1: FOLLOWER_1 + '\nh = ["t", "0", "0", "0"]',
        'id = "2"\ngroup = "1"\nvehicle = "paper_follower_a"':
        'id = "2"\ngroup = "1"\nh = ["0", "0", "0", "0"]\nvehicle = "paper_follower_a"',
        'id = "3"\ngroup = "1"\nvehicle = "paper_follower_b"':
        'id = "3"\ngroup = "1"\nh = ["0", "0", "0", "0"]\nvehicle = "paper_follower_b"',
        'id = "4"\ngroup = "1"\nvehicle = "paper_follower_b"':
        'id = "4"\ngroup = "1"\nh = ["0", "0", "0", "0"]\nvehicle = "paper_follower_b"'}),
        ["follower 1", "formation infeasible", "Eq. (6)", "at t ="]),
    "unsafe_expression": (dict(replace={
        'formation = { kind = "rotating_polygon", radius_m = 15.0, phase_step_rad = 1.5707963267948966 }':
        'formation = { kind = "expressions" }',
        FOLLOWER_1: FOLLOWER_1 + "\nh = [\"__import__('os').system('true')\", \"0\", \"0\", \"0\"]"}),
        ["followers[0].h", "not allowed"]),
    "not_reachable": (dict(replace={'pinning = { "1" = 1.0, "5" = 1.0 }': 'pinning = { "1" = 1.0 }'}),
                      ["follower 5", "not reachable"]),
    "inter_group_sum": (dict(replace={'["7", "5"]]': '["7", "5"], ["1", "5"]]'}),
                        ["follower 1", "inter-group weights", "sum to"]),
    "mu_below_bound": (dict(replace={"[design]\nQ = { eye = 4 }": "[design]\nQ = { eye = 4 }\nmu = 1.0"}),
                       ["mu = 1", "below the bound", "2.68"]),
    "k1_not_hurwitz": (dict(replace={FOLLOWER_1: FOLLOWER_1 + "\nK1 = { kron_eye = 2, block = [[5, 0]] }"}),
                       ["follower 1", "A + B K1 is not Hurwitz"]),
    "l0_not_hurwitz": (dict(replace={FOLLOWER_1: FOLLOWER_1 + "\nL0 = { kron_eye = 2, block = [[0], [10]] }"}),
                       ["follower 1", "A + L0 C is not Hurwitz"]),
    "safety_inconsistent": (dict(replace={"D_CA_max = 1.0": "D_CA_max = 0.5"}),
                            ["safety", "inconsistent safety distances", "D_CA_max"]),
    "nan_in_x0": (dict(replace={"x0 = [-16.053, 0.140, -1.637, -0.129]": "x0 = [nan, 0.140, -1.637, -0.129]"}),
                  ["followers[0].x0", "non-finite"]),
    "inf_parameter": (dict(replace={"k_CA = 3e-6": "k_CA = inf"}), ["safety.k_CA", "finite"]),
    "nan_in_vehicle_matrix": (dict(replace=use_vehicle("nanmat"), vehicles={"nanmat": vehicle(
        "[[0, 1, 0, 0], [-3, nan, 0, 0], [0, 0, 0, 1], [0, 0, -3, -3]]")}), ["nanmat.toml", "model.A", "non-finite"]),
    "unknown_vehicle": (dict(replace=use_vehicle("no_such_vehicle")), ["no_such_vehicle", "not found"]),
    "unknown_group": (dict(replace={FOLLOWER_1: FOLLOWER_1.replace('group = "1"', 'group = "9"')}),
                      ["followers[0].group", "unknown group"]),
    # ---- found by the fuzz: integers float() cannot hold, anywhere a number is read
    "huge_horizon": huge("horizon_s = 40.0", "horizon_s"),
    "huge_rate": huge("rate_hz = 50.0", "rate_hz"),
    "huge_lat": huge("lat_deg = 47.397742", "origin.lat_deg"),
    "huge_lon": huge("lon_deg = 8.545594", "origin.lon_deg"),
    "huge_origin_alt": huge("alt_m = 488.0", "origin.alt_m"),
    "huge_altitude": huge("altitude_m = 30.0", "groups[0].altitude_m"),
    "huge_radius": (dict(replace={POLYGON_1: POLYGON_1.replace("15.0", HUGE)}),
                    ["groups[0].formation.radius_m", "(0, 10000]", "401 digits"]),
    "huge_phase_step": (dict(replace={POLYGON_1: POLYGON_1.replace("1.5707963267948966", HUGE)}),
                        ["groups[0].formation.phase_step_rad", "[-6.28319, 6.28319]"]),
    "huge_in_matrix": (dict(replace={"Q = { eye = 4 }": "Q = { diag = [1, 1, 1, " + HUGE + "] }"}),
                       ["design.Q.diag", "within ±1e+06", "401 digits"]),
    "huge_in_expression": (expression(HUGE), ["followers[0].h", "out of range"]),
    "huge_edge_weight": (dict(replace={'["1", "2"]': '["1", "2", ' + HUGE + "]"}),
                         ["topology.edges[0]", "weight", "[-1000, 1000]"]),
    "too_many_digits": (dict(replace={"horizon_s = 40.0": "horizon_s = " + "9" * 5000}),
                        ["mission.toml", "malformed TOML", "Exceeds the limit"]),
    # ---- scalars where an array is expected, and other wrong types
    "edges_scalar": (dict(replace={'edges = [["1", "2"]': 'edges = 7\nold = [["1", "2"]'}),
                     ["topology.edges", "expected an array, got an integer"]),
    "x0_scalar": (dict(replace={"x0 = [-16.053, 0.140, -1.637, -0.129]": "x0 = 5"}),
                  ["followers[0].x0", "expected an array of numbers"]),
    "h_scalar": (dict(replace={POLYGON_1: 'formation = { kind = "expressions" }',
                               FOLLOWER_1: FOLLOWER_1 + '\nh = "t"'}),
                 ["followers[0].h", "expected an array"]),
    "matrix_scalar": (dict(replace={"A0 = { kron_eye = 2, block = [[0, 1], [-1, 0]] }": "A0 = 3"}),
                      ["leader_model.A0", "expected a matrix"]),
    "table_scalar": (dict(replace={"[leader_model]": "leader_model = 3\n[leader_modelx]"}),
                     ["mission.toml: leader_model", "expected a table, got an integer"]),
    # ---- nesting: tomllib, the matrix parser and the expression builder all recurse
    "deep_array": (dict(append="\nx = " + "[" * 5000 + "]" * 5000 + "\n"),
                   ["safety.x", "nested deeper than 16 levels"]),
    "deep_inline_table": (dict(append="\n[extra]\ny = " + "{ a = " * 3000 + "1" + " }" * 3000 + "\n"),
                          ["extra.y", "nested deeper than 16 levels"]),
    "deep_dotted_key": (dict(append="\n" + ".".join(["a"] * 2000) + " = 1\n"),
                        ["safety.a.a.a", "nested deeper than 16 levels"]),
    "deep_matrix_blocks": (dict(replace={"Q = { eye = 4 }": "Q = " + "{ kron_eye = 1, block = " * 30 + "[[1]]"
                                         + " }" * 30}), ["design.Q", "nested deeper than 16 levels"]),
    # ---- expressions: length, depth and size bounded before Python's parser sees them
    "expression_10000_minuses": (expression("-" * 10000 + "t"), ["followers[0].h", "longer than 1000 characters"]),
    "expression_50000_terms": (expression("+".join(["t"] * 50000)), ["followers[0].h", "longer than 1000"]),
    "expression_deep": (expression("-" * 400 + "t"), ["followers[0].h", "nested deeper than 32 levels"]),
    "expression_many_nodes": (expression(balanced(128)), ["followers[0].h", "more than 256 nodes"]),
    "expression_t_pow_t": (expression("t**t"), ["followers[0].h", "h'[0] is not finite at t = 0 s"]),
    "expression_nan": (expression("sqrt(t - 1)"), ["followers[0].h", "h[0] is not finite at t = 0 s"]),
    "expression_overflow": (expression("exp(exp(t))"),
                            ["followers[0].h", "h'[0] = 1.02e+05 exceeds ±100000 at t = 2.23 s"]),
    "expression_pole_on_grid": (expression("1/(t - 0.01)"), ["followers[0].h", "not finite at t = 0.01 s"]),
    # ---- sizes: nothing is allocated before its size is checked
    "eye_100000": (dict(replace={"Q = { eye = 4 }": "Q = { eye = 100000 }"}),
                   ["design.Q", "eye must be an integer in [1, 64], got 100000"]),
    "kron_too_big": (dict(replace={"A0 = { kron_eye = 2,": "A0 = { kron_eye = 40,"}),
                     ["leader_model.A0", "exceeds 64 rows or columns"]),
    "zeros_too_big": (dict(replace={"Q = { eye = 4 }": "Q = { zeros = [100000, 100000] }"}),
                      ["design.Q", "rows must be an integer in [0, 64]"]),
    "too_many_states": (dict(replace={"A0 = { kron_eye = 2, block = [[0, 1], [-1, 0]] }": "A0 = { eye = 20 }"}),
                        ["leader_model.A0", "at most 16 states"]),
    "q_not_symmetric": (dict(replace={"Q = { eye = 4 }": "Q = [[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], "
                                                         "[0, 0, 0, 1]]"}),
                        ["design.Q", "symmetric"]),
    "q_not_definite": (dict(replace={"Q = { eye = 4 }": "Q = { diag = [1, 1, 1, -1] }"}),
                       ["design.Q", "positive definite", "-1"]),
    # ---- magnitudes that used to hang the integrator: a stated, physical range
    "pinning_1e308": (dict(replace={'pinning = { "1" = 1.0': 'pinning = { "1" = 1e308'}),
                      ["topology.pinning.1", "[0, 1000]"]),
    "weight_1e308": (dict(replace={'["1", "2"]': '["1", "2", 1e308]'}), ["topology.edges[0]", "[-1000, 1000]"]),
    "mu_1e308": (dict(replace={"[design]\nQ = { eye = 4 }": "[design]\nQ = { eye = 4 }\nmu = 1e308"}),
                 ["design.mu", "(0, 1000]"]),
    "k_CA_1e308": (dict(replace={"k_CA = 3e-6": "k_CA = 1e308"}), ["safety.k_CA", "(0, 1000]"]),
    "field_too_stiff": (dict(replace={"D_CA_max = 1.0": "D_CA_max = 0.651", "v_CA = 5.0": "v_CA = 20"}),
                        ["safety.k_CA", "too stiff"]),
    "field_gap_too_small": (dict(replace={"D_CA_max_exp = 1.1": "D_CA_max_exp = 1.0000001"}),
                            ["safety.D_CA_max_exp", "at least 0.001 m"]),
    "turn_rate_1e300": (dict(replace={POLYGON_1: POLYGON_1.replace("radius_m", "rate_rad_s = 1e300, radius_m")}),
                        ["groups[0].formation.rate_rad_s", "[-10, 10]"]),
    "altitude_1e308": (dict(replace={"altitude_m = 30.0": "altitude_m = 1e308"}),
                       ["groups[0].altitude_m", "[-1000, 10000]"]),
    "name_100000": (dict(replace={'name = "atmospheric_monitoring"': 'name = "' + "a" * 100_000 + '"'}),
                    ["mission.toml: name", "at most 256 characters"]),
    "description_100000": (dict(replace={'description = "Two groups': 'description = "' + "a" * 100_000}),
                           ["description", "at most 4096 characters"]),
    # ---- accepted silently before
    "phase_step_zero": (dict(replace={POLYGON_1: POLYGON_1.replace("1.5707963267948966", "0")}),
                        ["groups[0].formation.phase_step_rad", "puts followers 1 and 2 on the same slot"]),
    "phase_step_full_turn": (dict(replace={POLYGON_1: POLYGON_1.replace("1.5707963267948966", "3.141592653589793")}),
                             ["groups[0].formation.phase_step_rad", "followers 1 and 3 on the same slot"]),
    "id_too_long": (dict(replace={FOLLOWER_1: FOLLOWER_1.replace('id = "1"', 'id = "' + "x" * 65 + '"')}),
                    ["followers[0].id", "1 to 64 ASCII letters", "Zenoh key chunk"]),
    "id_bad_first_character": (dict(replace={FOLLOWER_1: FOLLOWER_1.replace('id = "1"', 'id = "-1"')}),
                               ["followers[0].id", "starting with a letter or digit"]),
    "spread_unknown_group": (dict(append='\n[initial]\nseed = 1\nspread_m = { "9" = 2.0 }\n'),
                             ["initial.spread_m.9", "unknown group"]),
    "profile_not_toml": (dict(replace=use_vehicle("/etc/passwd")),
                         ["mission.toml: followers[0].vehicle", "'/etc/passwd' is not a .toml file"]),
    "profile_is_a_mission": (dict(replace=use_vehicle("mission.toml")), ["mission.toml", "input", "missing"]),
    "leader_profile_checked": (dict(replace={LEADER_1: LEADER_1.replace("paper_leader", "nostab")},
                                    vehicles={"nostab": vehicle("{ kron_eye = 2, block = [[1, 0], [0, -1]] }")}),
                               ["leader L1", "not stabilizable"]),
    "leader_gains_checked": (dict(replace={LEADER_1: LEADER_1.replace("paper_leader", "badk1")},
                                  vehicles={"badk1": vehicle(
                                      "{ kron_eye = 2, block = [[0, 1], [-3, -3]] }",
                                      extra="[gains]\nK1 = { kron_eye = 2, block = [[5, 0]] }")}),
                             ["leader L1", "A + B K1 is not Hurwitz"]),
    # ---- profiles
    "profile_lqr_R_singular": (dict(replace=use_vehicle("lqrr"), vehicles={"lqrr": vehicle(
        "{ kron_eye = 2, block = [[0, 1], [-3, -3]] }", extra="[gains]\nlqr_R = [[1, 0], [0, 0]]")}),
        ["lqrr.toml", "gains.lqr_R", "positive definite"]),
    "profile_lqr_Q_not_symmetric": (dict(replace=use_vehicle("lqrq"), vehicles={"lqrq": vehicle(
        "{ kron_eye = 2, block = [[0, 1], [-3, -3]] }",
        extra="[gains]\nlqr_Q = [[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]")}),
        ["lqrq.toml", "gains.lqr_Q", "symmetric"]),
    "profile_lqr_Q_negative": (dict(replace=use_vehicle("lqrn"), vehicles={"lqrn": vehicle(
        "{ kron_eye = 2, block = [[0, 1], [-3, -3]] }", extra="[gains]\nlqr_Q = { eye = 4, scale = -1 }")}),
        ["lqrn.toml", "gains.lqr_Q", "positive semidefinite"]),
    "profile_huge_delay": (dict(replace=use_vehicle("slow"), vehicles={"slow": "delay_s = " + HUGE + "\n" + vehicle(
        "{ kron_eye = 2, block = [[0, 1], [-3, -3]] }")}), ["slow.toml", "delay_s", "[0, 2]"]),
    "profile_huge_limit": (dict(replace=use_vehicle("fast"), vehicles={"fast": vehicle(
        "{ kron_eye = 2, block = [[0, 1], [-3, -3]] }", extra="[limits]\nspeed_m_s = 1e308")}),
        ["fast.toml", "limits.speed_m_s", "(0, 1000]"]),
    "profile_eye_100000": (dict(replace=use_vehicle("bigA"), vehicles={"bigA": vehicle("{ eye = 100000 }")}),
                           ["bigA.toml", "model.A", "[1, 64]"]),
    "profile_not_found_at_key": (dict(replace=use_vehicle("bad name")), ["followers[0].vehicle", "not found"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_gives_one_line(case, mission_copy, capsys):
    edit, fragments = CASES[case]
    path = mission_copy(**edit)
    code = main(["design", str(path)])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for frag in fragments:
        assert frag in lines[0], f"{frag!r} not in {lines[0]!r}"


def test_bad_input_in_a_process_has_no_traceback(mission_copy):
    path = mission_copy(**CASES["not_reachable"][0])
    out = subprocess.run([sys.executable, "-m", "gfmav", "simulate", str(path)],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert out.stderr.startswith("gfmav: error:") and "not reachable" in out.stderr


def test_missing_mission_file(tmp_path, capsys):
    assert main(["design", str(tmp_path / "nope.toml")]) == 2
    assert "no such file" in capsys.readouterr().err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("gfmav: error: ") and "Traceback" not in err
    return lines[0]


def test_non_utf8_bytes(mission_copy, capsys):
    path = mission_copy()
    text = path.read_bytes()
    path.write_bytes(text + b"# \xff\xfe not text\n")
    assert main(["design", str(path)]) == 2
    line = one_line(capsys.readouterr().err)
    lines = text.count(b"\n")
    assert f"mission.toml: line {lines + 1}: not UTF-8 text (byte 0xff" in line


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_dev_zero_is_refused_unread(capsys):
    assert main(["design", "/dev/zero"]) == 2
    assert "/dev/zero: is not a regular file" in one_line(capsys.readouterr().err)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")
def test_named_pipe_does_not_block(tmp_path, capsys):
    fifo = tmp_path / "mission.toml"
    os.mkfifo(fifo)

    def unblock():  # only matters if the loader blocked on the pipe: then the test fails, not hangs
        try:
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        except OSError:
            pass

    timer = threading.Timer(5.0, unblock)
    timer.start()
    try:
        assert main(["design", str(fifo)]) == 2
    finally:
        timer.cancel()
    assert "is not a regular file" in one_line(capsys.readouterr().err)


def test_oversized_file(mission_copy, capsys):
    from gfmav.strict_toml import MAX_FILE_BYTES

    path = mission_copy(append="#" + "x" * MAX_FILE_BYTES + "\n")
    assert main(["design", str(path)]) == 2
    assert "mission.toml: larger than 32 MiB" in one_line(capsys.readouterr().err)


def test_folder(tmp_path, capsys):
    assert main(["design", str(tmp_path)]) == 2
    assert "is a folder" in one_line(capsys.readouterr().err)


def test_parse_matrix_refuses_deep_blocks_without_recursing():
    from gfmav.errors import ConfigError
    from gfmav.strict_toml import parse_matrix

    value: object = [[1.0]]
    for _ in range(100_000):
        value = {"kron_eye": 1, "block": value}
    with pytest.raises(ConfigError, match="nested deeper than 16 levels"):
        parse_matrix(value, "f.toml: A")


def test_id_rule_is_the_zenoh_key_chunk_rule():
    from gfmav.bus.keys import MAX_NAME_LEN, check_name
    from gfmav.errors import ConfigError
    from gfmav.mission import MAX_ID_LEN, _id
    from gfmav.strict_toml import Table

    assert MAX_ID_LEN == MAX_NAME_LEN
    for name in ["1", "L1", "a-b", "a_b", "a.b", "-a", "_a", ".a", "a b", "a/b", "a*", "é", "a" * 64, "a" * 65, ""]:
        try:
            check_name(name)
            zenoh_ok = True
        except ConfigError:
            zenoh_ok = False
        try:
            _id(Table({"id": name}, "f.toml"), "id")
            mission_ok = True
        except ConfigError:
            mission_ok = False
        assert mission_ok == zenoh_ok, name


def _paper_problem(**follower):
    from gfmav.core.design import FollowerSpec, Problem
    from gfmav.core.dynamics import LinearModel
    from gfmav.core.graph import Topology

    model = LinearModel(np.kron(np.eye(2), [[0, 1], [-3, -3]]), np.kron(np.eye(2), [[0], [1]]),
                        np.kron(np.eye(2), [[1, 0]]))
    spec = dict(id="1", model=model, formation=None) | follower
    return Problem(A0=np.kron(np.eye(2), [[0, 1], [-1, 0]]), C0=np.kron(np.eye(2), [[1, 0]]),
                   followers=[FollowerSpec(**spec)], horizon_s=10.0,
                   topology=Topology(adjacency=np.zeros((1, 1)), pinning=np.ones(1), group=np.zeros(1, int)))


@pytest.mark.parametrize("h", [["log(0*t)", "0", "0", "0"], ["0", "0", "0", "sqrt(t - 1)"], ["t**t", "0", "0", "0"]])
def test_design_refuses_formations_that_are_not_finite(h):
    from gfmav.core.design import design
    from gfmav.core.formation import ExpressionFormation
    from gfmav.errors import DesignError

    with np.errstate(all="raise"), pytest.raises(DesignError, match=r"follower 1: formation h or h' is not finite"):
        design(_paper_problem(formation=ExpressionFormation.parse(h)))


@pytest.mark.parametrize("weights, message", [
    (dict(lqr_R=-np.eye(2)), "lqr_R must be symmetric positive definite"),
    (dict(lqr_R=np.zeros((2, 2))), "lqr_R must be symmetric positive definite"),
    (dict(lqr_Q=np.triu(np.ones((4, 4)))), "lqr_Q must be symmetric positive semidefinite"),
    (dict(lqr_Q=-np.eye(4)), "lqr_Q must be symmetric positive semidefinite"),
    (dict(lqr_Q=np.eye(3)), "lqr_Q must be a finite 4x4 matrix"),
    (dict(lqr_R=np.full((2, 2), np.nan)), "lqr_R must be a finite 2x2 matrix"),
])
def test_design_checks_lqr_weights_before_scipy(weights, message):
    from gfmav.core.design import design
    from gfmav.core.formation import ExpressionFormation
    from gfmav.errors import DesignError

    with pytest.raises(DesignError, match=f"follower 1: {message}"):
        design(_paper_problem(formation=ExpressionFormation.parse(["0"] * 4), **weights))


def test_simulate_refuses_huge_altitude_before_plotting(mission_copy, tmp_path, capsys):
    path = mission_copy(replace={"altitude_m = 30.0": "altitude_m = 1e308"})
    assert main(["simulate", str(path), "--out", str(tmp_path / "run")]) == 2
    assert "groups[0].altitude_m: must be in [-1000, 10000]" in one_line(capsys.readouterr().err)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("ref, fragment", [
    ("/etc/passwd", "'/etc/passwd' is not a .toml file"),
    ("x" * 5000, "is not a profile name or a path"),
    ("x" * 300 + "/y.toml", "not found"),
    ("nope", "'nope' not found"),
])
def test_profile_reference_is_one_line(ref, fragment):
    from gfmav.errors import ConfigError
    from gfmav.vehicle import load_vehicle

    with pytest.raises(ConfigError) as err:
        load_vehicle(ref)
    assert fragment in str(err.value) and "\n" not in str(err.value)


def test_profile_pointing_at_a_device_is_refused(tmp_path):
    from gfmav.errors import ConfigError
    from gfmav.vehicle import load_vehicle

    if not os.path.exists("/dev/zero"):
        pytest.skip("needs /dev/zero")
    (tmp_path / "zero.toml").symlink_to("/dev/zero")
    with pytest.raises(ConfigError, match="zero.toml: is not a regular file"):
        load_vehicle(tmp_path / "zero.toml")
