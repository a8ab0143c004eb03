"""The closed-loop fit on simulated flights: known first- and second-order models, with and
without an input delay, measurement noise, jittered sample and setpoint times, a feedback
that returns the vehicle to its start (the data are closed-loop, as in a flight)."""

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.signal import freqs

from gfmav.core.identify import DELAY_MIN_S, MAX_DELAY_S, closed_loop_blocks, fit_closed_loop

G = 9.80665


def simulate_flight(A, B, kind, amplitude, duration_s=30.0, delay_s=0.0, noise=(0.01, 0.01), seed=0):
    """One axis pair ``x' = (I2 ⊗ A) x + (I2 ⊗ B) u(t − d)``: setpoints about every 20 ms
    (jittered), computed from the latest noisy sample (every ~20 ms, jittered) as steps of
    ±amplitude held 0.6-1.8 s plus a return-to-start feedback; exact matrix exponential per
    interval between events. Returns t, (t_u, u), pos, vel."""
    rng = np.random.default_rng(seed)
    n = A.shape[0]
    t_s = np.cumsum(rng.uniform(0.012, 0.028, int(duration_s / 0.01)))
    t_s = t_s[t_s < duration_s]
    t_c = np.cumsum(rng.uniform(0.010, 0.030, int(duration_s / 0.01))) - 0.5
    t_c = t_c[t_c < duration_s]
    switch = np.cumsum(rng.uniform(0.6, 1.8, (200, 2)), axis=0)
    events = sorted([(t, 0) for t in t_s] + [(t, 1) for t in t_c] + [(t + delay_s, 2) for t in t_c])
    x = np.zeros((2, n))
    t_now, u_act, applied = events[0][0], np.zeros(2), 0
    sent, meas, last = [], [], (np.zeros(2), np.zeros(2))
    for t, what in events:
        if t > t_now:
            M = np.zeros((n + 1, n + 1))
            M[:n, :n], M[:n, n] = A * (t - t_now), B[:, 0] * (t - t_now)
            E = sla.expm(M)
            x = x @ E[:n, :n].T + np.outer(u_act, E[:n, n])
            t_now = t
        if what == 0:
            p = x[:, 0] + rng.normal(0, noise[0], 2)
            v = x[:, 1] + rng.normal(0, noise[1], 2)
            meas.append((t, p, v))
            last = (p, v)
        elif what == 1:
            level = np.where(np.searchsorted(switch[:, 0], t) % 2, 1.0, -1.0), \
                np.where(np.searchsorted(switch[:, 1], t) % 2, -1.0, 1.0)
            p, v = last
            fb = -0.3 * p if kind == "velocity" else (-p - 1.4 * v) / (G if kind == "attitude" else 1.0)
            sent.append((t, amplitude * np.array(level, float) + fb))
        else:
            u_act = sent[applied][1]
            applied += 1
    t = np.array([m[0] for m in meas])
    t_u = np.array([s[0] for s in sent])
    u = np.array([s[1] for s in sent])
    return t, t_u, u, np.array([m[1] for m in meas]), np.array([m[2] for m in meas])


def rel(a, b):
    return abs(a - b) / abs(b)


CASES = {
    # name: (A block, B block, kind, amplitude, order, delay, expected parameters)
    "velocity_order1": ([[0, 1], [0, -2.0]], [[0], [2.0]], "velocity", 1.0, 1, 0.0,
                        {"tau_s": 0.5, "gain": 1.0}),
    "attitude_order1": ([[0, 1], [0, -0.3]], [[0], [G]], "attitude", 0.08, 1, 0.0,
                        {"gain": G, "drag_1_s": 0.3}),
    "acceleration_order1_delay": ([[0, 1], [0, -0.5]], [[0], [0.9]], "acceleration", 1.0, 1, 0.08,
                                  {"gain": 0.9, "drag_1_s": 0.5, "delay_s": 0.08}),
    "velocity_order2": ([[0, 1, 0], [0, 0, 1], [0, -16.0, -4.8]], [[0], [0], [16.0]], "velocity", 1.0, 2, 0.0,
                        {"omega_rad_s": 4.0, "zeta": 0.6, "gain": 1.0}),
    "velocity_order2_delay": ([[0, 1, 0], [0, 0, 1], [0, -16.0, -4.8]], [[0], [0], [16.0]], "velocity", 1.0, 2,
                              0.12, {"omega_rad_s": 4.0, "zeta": 0.6, "gain": 1.0, "delay_s": 0.12}),
    # a lagged acceleration loop, tau a' = k u - c v - a
    "attitude_order2": ([[0, 1, 0], [0, 0, 1], [0, -0.3 / 0.15, -1 / 0.15]], [[0], [0], [G / 0.15]], "attitude",
                        0.08, 2, 0.0, {"tau_s": 0.15, "gain": G, "drag_1_s": 0.3}),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_fit_recovers_known_models_within_2_percent(name):
    A, B, kind, amp, order, delay, expected = CASES[name]
    A, B = np.array(A, float), np.array(B, float)
    t, t_u, u, pos, vel = simulate_flight(A, B, kind, amp, delay_s=delay, seed=sorted(CASES).index(name))
    fit = fit_closed_loop(t, u, pos, vel, t_u=t_u, input_kind=kind, order=order, estimate_delay=delay > 0)
    errors = {k: rel(fit.params[k], v) for k, v in expected.items()}
    print(f"{name}: " + ", ".join(f"{k} {fit.params[k]:.5g} ({100 * e:.3f} %)" for k, e in errors.items())
          + f"; residual {fit.residual_vel_rms_m_s:.4f} m/s, {fit.residual_pos_rms_m:.4f} m, R2 {fit.r2_vel:.5f}")
    assert max(errors.values()) < 0.02, errors
    for axis in fit.per_axis:
        axis_errors = {k: rel(axis.params[k], v) for k, v in expected.items()}
        assert max(axis_errors.values()) < 0.02, (axis.axes, axis_errors)
    assert not fit.at_bound
    # noise of 0.01 m/s and 0.01 m: the residual is the noise
    assert 0.008 < fit.residual_vel_rms_m_s < 0.012 and 0.008 < fit.residual_pos_rms_m < 0.012
    if fit.delay_s < DELAY_MIN_S:
        np.testing.assert_allclose(fit.A_block, A, rtol=0.02, atol=1e-9)
        np.testing.assert_allclose(fit.B_block, B, rtol=0.02, atol=1e-9)


def test_max_delay_is_a_parameter_of_the_fit():
    """A 0.7 s delay (beyond the default bound of 0.5 s) is recovered within 2 % with
    ``max_delay_s=1.0``, together with the lag; at the default bound the fit reports it."""
    A, B = np.array([[0, 1], [0, -1 / 0.45]]), np.array([[0], [1 / 0.45]])
    t, t_u, u, pos, vel = simulate_flight(A, B, "velocity", 0.8, duration_s=40.0, delay_s=0.7, seed=11)
    fit = fit_closed_loop(t, u, pos, vel, t_u=t_u, estimate_delay=True, max_delay_s=1.0)
    print(f"delay {fit.delay_s:.5f} s, tau {fit.params['tau_s']:.5f} s, gain {fit.params['gain']:.5f}")
    assert rel(fit.delay_s, 0.7) < 0.02 and fit.params["delay_s"] == fit.delay_s
    assert rel(fit.params["tau_s"], 0.45) < 0.02 and rel(fit.params["gain"], 1.0) < 0.02
    assert not fit.at_bound and fit.max_delay_s == 1.0
    assert all(rel(a.delay_s, 0.7) < 0.02 for a in fit.per_axis)
    # the model is the delay-free lag; the Padé form holds the delay
    np.testing.assert_allclose(fit.A_block, A, rtol=0.02, atol=1e-9)
    assert fit.pade_blocks()[0].shape == (3, 3)
    bounded = fit_closed_loop(t, u, pos, vel, t_u=t_u, estimate_delay=True, per_axis=False)
    assert bounded.max_delay_s == MAX_DELAY_S == 0.5 and bounded.at_bound and bounded.delay_s == pytest.approx(0.5)


def test_fit_of_uniform_samples_without_separate_input_times():
    """Noise-free, the input changing at the samples (``t_u`` omitted): exact to 1e-6."""
    A, B = np.array([[0, 1], [0, -2.0]]), np.array([[0], [2.0]])
    h = 0.02
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A * h, B * h
    E = sla.expm(M)
    rng = np.random.default_rng(5)
    t = np.arange(0, 20, h)
    u = np.repeat(rng.choice([-1.0, 1.0], (len(t) // 50 + 1, 2)), 50, axis=0)[:len(t)]
    x = np.zeros((len(t), 2, 2))  # time, axis, [p, v]
    for k in range(len(t) - 1):
        x[k + 1] = x[k] @ E[:2, :2].T + np.outer(u[k], E[:2, 2])
    fit = fit_closed_loop(t, u, x[:, :, 0], x[:, :, 1])
    assert rel(fit.params["tau_s"], 0.5) < 1e-6 and rel(fit.params["gain"], 1.0) < 1e-6
    assert fit.r2_vel > 0.999999 and fit.residual_vel_rms_m_s < 1e-8


def test_pade_block_matches_the_delayed_transfer_function():
    d, a, b = 0.1, 2.0, 2.0
    A, B, C = closed_loop_blocks(1, [1.0, a], b, d)
    assert A.shape == (3, 3) and B.shape == (3, 1) and C.tolist() == [[1, 0, 0]]
    # velocity response: row 1 of the state
    w = np.array([0.3, 1.0, 3.0, 8.0])
    s = 1j * w
    H = np.array([(np.array([[0, 1, 0]]) @ np.linalg.solve(si * np.eye(3) - A, B))[0, 0] for si in s])
    expected = b / (s + a) * (1 - s * d / 2) / (1 + s * d / 2)
    np.testing.assert_allclose(H, expected, rtol=1e-12)
    # below DELAY_MIN_S the delay is left out
    A0, B0, _ = closed_loop_blocks(1, [1.0, a], b, DELAY_MIN_S / 2)
    assert A0.shape == (2, 2)


def test_order2_blocks_are_the_companion_form():
    A, B, C = closed_loop_blocks(2, [1.0, 4.8, 16.0], 16.0)
    np.testing.assert_array_equal(A, [[0, 1, 0], [0, 0, 1], [0, -16, -4.8]])
    np.testing.assert_array_equal(B, [[0], [0], [16]])
    _, h = freqs([16.0], [1.0, 4.8, 16.0], [0.0])
    assert abs(h[0] - 1.0) < 1e-12  # unit DC gain of the velocity


def test_joint_matrices_are_kronecker_blocks_picking_positions():
    A, B = np.array([[0, 1], [0, -2.0]]), np.array([[0], [2.0]])
    t, t_u, u, pos, vel = simulate_flight(A, B, "velocity", 1.0, duration_s=10.0, seed=9)
    fit = fit_closed_loop(t, u, pos, vel, t_u=t_u, per_axis=False)
    assert fit.per_axis == ()
    np.testing.assert_array_equal(fit.A, np.kron(np.eye(2), fit.A_block))
    np.testing.assert_array_equal(fit.C, [[1, 0, 0, 0], [0, 0, 1, 0]])
    np.testing.assert_allclose(fit.poles, [-1 / fit.params["tau_s"]])


def test_order2_fit_of_first_order_data_reports_the_bound():
    A, B = np.array([[0, 1], [0, -2.0]]), np.array([[0], [2.0]])
    t, t_u, u, pos, vel = simulate_flight(A, B, "velocity", 1.0, duration_s=10.0, noise=(1e-4, 1e-4), seed=2)
    fit = fit_closed_loop(t, u, pos, vel, t_u=t_u, order=2, per_axis=False)
    assert fit.at_bound
    assert min(fit.poles.real) < -500


N = 50
GOOD = dict(t=np.arange(N) * 0.02, u=np.zeros((N, 2)), pos=np.zeros((N, 2)), vel=np.zeros((N, 2)))


@pytest.mark.parametrize("change, message", [
    (dict(t=np.zeros((N, 2))), "t must be 1-D"),
    (dict(u=np.zeros((N, 3))), r"u must be \(50, 2\)"),
    (dict(pos=np.zeros((N - 1, 2))), r"pos must be \(50, 2\)"),
    (dict(vel=np.full((N, 2), np.nan)), "vel has a non-finite entry"),
    (dict(t=np.r_[np.arange(N - 1) * 0.02, 0.0]), "t must be strictly increasing"),
    (dict(t=np.arange(5.0), u=np.zeros((5, 2)), pos=np.zeros((5, 2)), vel=np.zeros((5, 2))),
     "at least 20 samples"),
    (dict(order=3), "order must be 1 or 2, got 3"),
    (dict(input_kind="thrust"), "input_kind must be one of"),
    (dict(t_u=np.arange(10) * 0.1), r"u must be \(10, 2\)"),
    (dict(t_u=np.arange(N)[::-1] * 0.1), "t_u must be non-decreasing"),
    (dict(max_delay_s=-1.0), "max_delay_s must be finite and >= 0"),
])
def test_bad_shapes_and_values_are_refused_with_a_clear_message(change, message):
    kwargs = {**GOOD, **change}
    with pytest.raises(ValueError, match=message):
        fit_closed_loop(kwargs.pop("t"), kwargs.pop("u"), kwargs.pop("pos"), kwargs.pop("vel"), **kwargs)


def test_core_identify_imports_no_io_modules():
    """No runtime module, and nothing beyond what numpy and scipy bring themselves (scipy
    imports ``socket`` through ``email.utils``)."""
    import subprocess
    import sys

    code = ("import sys, numpy, scipy.linalg, scipy.optimize\n"
            "before = set(sys.modules)\n"
            "import gfmav.core.identify\n"
            "io = ('pymavlink', 'zenoh', 'asyncio', 'socket', 'mavsdk', 'selectors')\n"
            "print(','.join(m for m in set(sys.modules) - before if m.split('.')[0] in io))\n"
            "print(','.join(m for m in ('pymavlink', 'zenoh', 'asyncio', 'mavsdk') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["", ""], out.stdout
