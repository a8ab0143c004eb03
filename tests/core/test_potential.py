"""Potential fields (Eqs. 17-20): continuity, SPEC §3.3/3.4 corrections, potentials, forces."""

import math

import numpy as np
import pytest

from gfmav.core.potential import (
    SafetyParams,
    force_magnitude,
    pair_forces,
    pair_indices,
    potential,
)

PAPER = SafetyParams(D_CA_min=0.65, D_CA_max=1.0, D_CA_max_exp=1.1, k_CA=3e-6, v_CA=5.0,
                     D_CM_max=55.0, D_CM_min=50.0, D_CM_min_exp=40.0, k_CM=0.01, v_CM=3.0)


@pytest.mark.parametrize("name", ["D_CA_max", "D_CA_max_exp", "D_CM_min_exp", "D_CM_min"])
def test_force_is_continuous_at_every_breakpoint(name):
    b = getattr(PAPER, name)
    eps = 1e-9
    left, right = force_magnitude(np.array([b - eps, b + eps]), PAPER)
    scale = max(abs(left), abs(right), 1e-12)
    assert abs(left - right) <= 1e-6 * scale + 1e-12


def test_force_is_stiff_near_the_collision_limit():
    # SPEC §1: ≈ 2e4 at 0.66 m with the paper's values
    assert force_magnitude(np.array([0.66]), PAPER)[0] == pytest.approx(3e-6 * 0.66 / 0.01 ** 5)
    assert force_magnitude(np.array([0.66]), PAPER)[0] > 1.9e4


def test_printed_f_bar_ca_would_jump_at_d_ca_max():
    # SPEC §3.3: with D_CM,min in f̄_CA (the paper's text) the force jumps at D_CA,max
    s = PAPER
    typo = s.k_CA * s.D_CA_max / (2 * abs(s.D_CA_max - s.D_CM_min) ** s.v_CA)
    power_side = s.k_CA * s.D_CA_max / (s.D_CA_max - s.D_CA_min) ** s.v_CA
    assert abs(2 * typo - power_side) > 0.5 * power_side
    assert 2 * s.f_bar_CA == pytest.approx(power_side)


def test_printed_f_cm_cosine_would_jump():
    # SPEC §3.4: with D_CA,min,exp (= D_CA,max,exp) in the cosine, f_CM is not 0 at D_CM,min,exp
    s = PAPER
    typo = -s.f_bar_CM * math.cos(s.omega_CM * (s.D_CM_min_exp - s.D_CA_max_exp)) + s.f_bar_CM
    assert abs(typo) > 1e-3 * abs(s.f_bar_CM)
    assert force_magnitude(np.array([s.D_CM_min_exp + 1e-9]), s)[0] == pytest.approx(0, abs=1e-12)


def test_signs_repel_near_attract_far_and_zero_between():
    f = force_magnitude(np.array([0.7, 1.05, 10.0, 45.0, 52.0]), PAPER)
    assert f[0] > 0 and f[1] > 0
    assert f[2] == 0
    assert f[3] < 0 and f[4] < 0


def test_outside_the_band_the_force_is_zero_by_definition():
    # the runtime reports these as safety events; the math does not invent a force there
    assert np.all(force_magnitude(np.array([0.1, 0.65, 55.0 + 1e-9, 80.0]), PAPER) == 0)


@pytest.mark.parametrize("D", [0.7, 0.9, 1.02, 1.08, 20.0, 41.0, 45.0, 49.9, 51.0, 54.0])
def test_potential_gradient_is_minus_the_force(D):
    e = 1e-6
    grad = (potential(D + e, PAPER) - potential(D - e, PAPER)) / (2 * e)
    f = force_magnitude(np.array([D]), PAPER)[0]
    assert grad == pytest.approx(-f, rel=1e-4, abs=1e-9)


def test_potential_is_infinite_at_the_limits_and_zero_between():
    assert potential(0.65, PAPER) == math.inf and potential(55.0, PAPER) == math.inf
    assert potential(20.0, PAPER) == 0.0
    assert potential(0.651, PAPER) > potential(0.7, PAPER) > potential(1.0, PAPER) > 0


def test_pair_forces_match_a_direct_double_sum():
    rng = np.random.default_rng(0)
    Y = rng.uniform(-3, 3, size=(6, 2))
    Y[1] = Y[0] + [0.66, 0.0]  # deep inside the collision band
    Y[5] = Y[4] + [0, 52.0]  # inside the connectivity band
    group = np.array([0, 0, 0, 1, 1, 1])
    I, J = pair_indices(group, "group")
    F, D = pair_forces(Y, I, J, PAPER)
    expect = np.zeros_like(Y)
    for i in range(6):
        for j in range(6):
            if i != j and group[i] == group[j]:
                d = Y[i] - Y[j]
                n = np.linalg.norm(d)
                expect[i] += force_magnitude(np.array([n]), PAPER)[0] * d / n
    np.testing.assert_allclose(F, expect, rtol=1e-12, atol=1e-15)
    assert np.abs(F[0]).max() > 1e3  # the collision pair really is active
    np.testing.assert_allclose(F.sum(axis=0), 0, atol=1e-9)  # action = reaction


def test_pair_modes():
    group = np.array([0, 0, 1, 1])
    adj = np.zeros((4, 4))
    adj[0, 2] = 1
    assert len(pair_indices(group, "group")[0]) == 2
    assert len(pair_indices(group, "all")[0]) == 6
    I, J = pair_indices(group, "edges", adj)
    assert list(zip(I, J, strict=True)) == [(0, 2)]
