"""Every bad input of the core issue gets one line naming the file/key/agent, exit status 2,
and no traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from gfmav.cli import main

FOLLOWER_1 = 'id = "1"\ngroup = "1"\nvehicle = "paper_follower_a"\nx0 = [-16.053, 0.140, -1.637, -0.129]'


def vehicle(A, B="{ kron_eye = 2, block = [[0], [1]] }", C="{ kron_eye = 2, block = [[1, 0]] }",
            extra=""):
    return f'input = "acceleration"\n[model]\nA = {A}\nB = {B}\nC = {C}\n{extra}'


def use_vehicle(name):
    return {FOLLOWER_1: FOLLOWER_1.replace("paper_follower_a", name)}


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
