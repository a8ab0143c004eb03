"""``gfmav identify`` end to end: a stub vehicle per profile (its own process, real UDP),
``gfmav identify`` flying it (its own process), the written profile against the stub's.
Both flights run at once (about 20 s of wall time together). Then the command's bad input."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gfmav.cli import main
from gfmav.core.identify import DELAY_MIN_S, MAX_DELAY_S, fit_closed_loop
from gfmav.identify import (
    ARDUPILOT_MAX_DELAY_S,
    ARDUPILOT_STEP_DWELL_S,
    ARDUPILOT_VELOCITY_AMPLITUDE,
    RETURN_FRACTION,
    Excitation,
    Flight,
    IdentifyPlan,
    default_amplitude,
    default_max_delay,
    fit_text,
    identify,
    profile_toml,
)
from gfmav.runtime.supervisor import free_udp_base, wait_for_ports
from gfmav.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parent.parent
PROFILES = {"velocity": "multirotor_velocity", "attitude": "multirotor_attitude"}
MAX_DISTANCE_M = 4.0
DURATION_S = 8.0

pytestmark = [pytest.mark.timeout(120)]


FLIGHTS = {
    # case: (profile, --max-distance, further arguments)
    "velocity": ("multirotor_velocity", MAX_DISTANCE_M, []),
    "attitude": ("multirotor_attitude", MAX_DISTANCE_M, []),
    "abort": ("multirotor_velocity", 0.3, []),
    # the stub flies arducopter_velocity's bounds; identify starts from wrong ones
    "reversals": ("arducopter_velocity", 10.0, ["--excitation", "reversals", "--duration", "15"]),
    # gfmav identify itself stopped for STALL_S during the excitation (SIGSTOP, SIGCONT)
    "stalled": ("multirotor_velocity", MAX_DISTANCE_M, []),
    # its stub stopped for good during the excitation
    "silenced": ("multirotor_velocity", MAX_DISTANCE_M, []),
}
STALL_S = 1.2
"""Beyond the 0.5 s after which telemetry counts as lost, and the 0.9-1.0 s for which a CI
run's ``gfmav identify`` did not run beside a flying mission."""
WRONG_SHAPING = {"shaping_accel_m_s2": 1.2, "shaping_jerk_m_s3": 12.0}


def _flavour(name: str):
    from sim_stub.flavours import flavour_for

    p = load_vehicle(ROOT / "vehicles" / f"{name}.toml")
    return flavour_for(p.autopilot, p.frame)


def _wrong_shaping_profile(out: Path) -> Path:
    """arducopter_velocity with :data:`WRONG_SHAPING` instead of its bounds."""
    text = (ROOT / "vehicles" / "arducopter_velocity.toml").read_text()
    for key, value in WRONG_SHAPING.items():
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
        assert n == 1, key
    path = out / "arducopter_velocity_wrong.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    """Every case flown at once: ``{case: (returncode, json or None, stderr, out dir)}``."""
    out = tmp_path_factory.mktemp("identify")
    base = free_udp_base(len(FLIGHTS))
    stubs, procs = [], {}
    try:
        for i, (name, _, _) in enumerate(FLIGHTS.values()):
            stubs.append(subprocess.Popen(
                [sys.executable, "-m", "sim_stub", "--profile", str(ROOT / "vehicles" / f"{name}.toml"),
                 "--base-port", str(base + i), "--duration", "100"],
                stdout=open(out / f"stub-{i}.log", "w"), stderr=subprocess.STDOUT))
        wait_for_ports([base + i + _flavour(name).ports.local_offset
                        for i, (name, _, _) in enumerate(FLIGHTS.values())], 20.0)
        for i, (case, (name, max_distance, extra)) in enumerate(FLIGHTS.items()):
            start = _wrong_shaping_profile(out) if case == "reversals" else ROOT / "vehicles" / f"{name}.toml"
            procs[case] = subprocess.Popen(
                [sys.executable, "-m", "gfmav", "identify", str(start), *extra,
                 "--mavlink", f"udpin:127.0.0.1:{base + i}", "--duration", str(DURATION_S),
                 "--altitude", "2", "--max-distance", str(max_distance), "--timeout", "20",
                 "--out", str(out / f"{case}.toml"), "--save-data", str(out / f"{case}.npz"), "--json"],
                stdout=subprocess.PIPE, stderr=open(out / f"{case}.err", "w"), text=True)
        cases = list(FLIGHTS)
        _stop_during_excitation(out / "stalled.err", procs["stalled"], STALL_S)
        _stop_during_excitation(out / "silenced.err", stubs[cases.index("silenced")], None)
        results = {}
        for case, p in procs.items():
            stdout, _ = p.communicate(timeout=90)
            stderr = (out / f"{case}.err").read_text()
            results[case] = (p.returncode, json.loads(stdout) if p.returncode == 0 else None, stderr, out)
        return results
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        for s in stubs:
            s.send_signal(signal.SIGCONT)
            s.terminate()
            s.wait(10)


def _stop_during_excitation(err: Path, proc, for_s: float | None) -> None:
    """2 s into the excitation ``gfmav identify`` announces in ``err``, stop ``proc``
    (SIGSTOP) for ``for_s`` (``None``: until the end), in a thread of its own."""
    def run():
        deadline = time.monotonic() + 60
        while "excitation of" not in err.read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                return
            time.sleep(0.05)
        time.sleep(2.0)
        proc.send_signal(signal.SIGSTOP)
        if for_s is not None:
            time.sleep(for_s)
            proc.send_signal(signal.SIGCONT)

    threading.Thread(target=run, daemon=True).start()


def test_reversals_recover_the_stubs_shaping_bounds_from_wrong_ones(flights):
    """The stub flies arducopter_velocity's acceleration and jerk bounds (2.5 m/s², 5 m/s³);
    the reversals flight, fitted from 1.2 and 12, gives them back and keeps the lag."""
    code, fit, stderr, out = flights["reversals"]
    assert code == 0, stderr
    truth = load_vehicle(ROOT / "vehicles" / "arducopter_velocity.toml")
    fitted = load_vehicle(out / "reversals.toml")
    assert fitted.limits.shaping_accel_m_s2 == pytest.approx(truth.limits.shaping_accel_m_s2, rel=0.05)
    assert fitted.limits.shaping_jerk_m_s3 == pytest.approx(truth.limits.shaping_jerk_m_s3, rel=0.2)
    np.testing.assert_array_equal(fitted.model.A, truth.model.A)
    assert fitted.delay_s == truth.delay_s            # --delay not given: kept
    assert fitted.identified_at == {"WP_ACC": 2.5, "PSC_JERK_NE": 5.0}    # as the stub answered
    assert fit["residual_vel_rms_m_s"] < 0.5 * fit["start_residual_vel_rms_m_s"], fit
    print(f"reversals on the stub: {fit}")


def _rel_error(a: np.ndarray, b: np.ndarray) -> float:
    """Largest relative error over the nonzero entries of ``b``; zeros must stay zeros."""
    nz = b != 0
    assert np.all(a[~nz] == 0), a
    return float(np.max(np.abs(a[nz] - b[nz]) / np.abs(b[nz])))


@pytest.mark.parametrize("kind", sorted(PROFILES))
def test_identified_profile_matches_the_stub_within_2_percent(flights, kind):
    rc, result, stderr, out = flights[kind]
    assert rc == 0, stderr
    stub = load_vehicle(ROOT / "vehicles" / f"{PROFILES[kind]}.toml")
    fitted = load_vehicle(out / f"{kind}.toml")
    assert (fitted.input, fitted.autopilot, fitted.frame) == (stub.input, stub.autopilot, stub.frame)
    assert fitted.limits == stub.limits
    err_A = _rel_error(fitted.model.A, stub.model.A)
    err_B = _rel_error(fitted.model.B, stub.model.B)
    print(f"{kind}: A {100 * err_A:.3f} %, B {100 * err_B:.3f} %, params {result['params']}, "
          f"residual {result['residual_vel_rms_m_s']:.2e} m/s, link {result['flight']['link_delay_s'] * 1e3:.2f} ms")
    assert err_A < 0.02 and err_B < 0.02
    np.testing.assert_array_equal(fitted.model.C, stub.model.C)
    assert result["r2_vel"] > 0.999 and not result["at_bound"]
    assert set(result["per_axis"]) == {"north", "east"}


@pytest.mark.parametrize("kind", sorted(PROFILES))
def test_flight_stayed_within_max_distance(flights, kind):
    rc, result, stderr, out = flights[kind]
    assert rc == 0, stderr
    data = np.load(out / f"{kind}.npz")
    dist = np.linalg.norm(data["pos_ne"] - data["start_ne"], axis=1)
    assert result["flight"]["max_distance_m"] <= MAX_DISTANCE_M
    assert dist.max() <= MAX_DISTANCE_M
    assert dist.max() > 0.1  # it did move
    span = data["t"][-1] - data["t"][0]
    assert DURATION_S - 0.5 < span <= DURATION_S and len(data["t"]) > 30 * DURATION_S
    assert "released in AUTO.LOITER" in stderr


def test_leaving_max_distance_aborts_to_hold_with_one_line(flights):
    rc, _, stderr, out = flights["abort"]
    lines = stderr.strip().splitlines()
    assert rc == 2, stderr
    assert lines[-1].startswith("gfmav: error: vehicle ") and "beyond --max-distance 0.3 m" in lines[-1]
    assert "released in AUTO.LOITER" in stderr
    assert not (out / "abort.toml").exists()


def test_a_stall_of_identify_itself_is_not_taken_for_lost_telemetry(flights):
    """Stopped for longer than telemetry may be old, the process finds its vehicle's samples
    waiting in the socket when it runs again, and flies on."""
    rc, result, stderr, out = flights["stalled"]
    assert rc == 0, stderr
    t = np.load(out / "stalled.npz")["t_u"]
    assert np.diff(t).max() > STALL_S - 0.1     # it was stopped
    assert "released in AUTO.LOITER" in stderr


def test_a_vehicle_that_goes_silent_aborts_the_excitation_with_one_line(flights):
    rc, _, stderr, out = flights["silenced"]
    lines = stderr.strip().splitlines()
    assert rc == 2, stderr
    assert re.fullmatch(r"gfmav: error: vehicle telemetry lost for 0\.[5-9] s during the excitation",
                        lines[-1]), lines[-3:]
    assert not (out / "silenced.toml").exists()


def test_delay_fitted_to_the_stub_flight_is_below_the_pade_threshold(flights):
    rc, _, stderr, out = flights["velocity"]
    assert rc == 0, stderr
    d = np.load(out / "velocity.npz")
    fit = fit_closed_loop(d["t"], d["u"], d["pos_ne"], d["vel_ne"], t_u=d["t_u"], estimate_delay=True,
                          per_axis=False)
    print(f"delay on the stub: {fit.delay_s * 1e3:.3f} ms")
    assert fit.delay_s < DELAY_MIN_S and fit.A_block.shape == (2, 2)


def _uniform_flight(A: np.ndarray, B: np.ndarray, delay_steps: int = 0, h: float = 0.02, seed: int = 4):
    """Exact samples every ``h`` of ``I2 ⊗ (A, B)`` under random steps, the input delayed by
    whole samples."""
    import scipy.linalg as sla

    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n:] = A * h, B * h
    E = sla.expm(M)
    rng = np.random.default_rng(seed)
    t = np.arange(0, 12, h)
    u = np.repeat(rng.choice([-1.0, 1.0], (len(t) // 40 + 1, 2)), 40, axis=0)[:len(t)]
    u[:40] = 0.0  # at rest before the steps (the fit takes the first input to hold before it)
    u_act = np.vstack([np.zeros((delay_steps, 2)), u])[:len(t)]
    x = np.zeros((len(t), 2, n))
    for k in range(len(t) - 1):
        x[k + 1] = x[k] @ E[:n, :n].T + np.outer(u_act[k], E[:n, n])
    return t, u, x[:, :, 0], x[:, :, 1]


def test_written_profiles_of_every_structure_load(tmp_path):
    """Order 1, order 2 and a delay, as written, are read back to the same matrices; the fits
    of exact data are the models. The delay is the top-level ``delay_s`` with the delay-free
    lag as the model, or with ``pade`` a Padé state of the model."""
    base = load_vehicle(ROOT / "vehicles" / "multirotor_velocity.toml")
    first = (np.array([[0, 1], [0, -2.0]]), np.array([[0], [2.0]]))
    second = (np.array([[0, 1, 0], [0, 0, 1], [0, -16.0, -4.8]]), np.array([[0], [0], [16.0]]))
    for name, (A, B), order, steps in (("p1", first, 1, 0), ("p2", second, 2, 0), ("p1d", first, 1, 5)):
        t, u, pos, vel = _uniform_flight(A, B, steps)
        fit = fit_closed_loop(t, u, pos, vel, order=order, estimate_delay=steps > 0, per_axis=False)
        assert abs(fit.delay_s - 0.02 * steps) < 1e-6
        path = tmp_path / f"{name}.toml"
        path.write_text(profile_toml(fit, base, name, None, "steps", date="2025-01-01"))
        prof = load_vehicle(path)
        np.testing.assert_allclose(prof.model.A, fit.A, rtol=1e-8)
        np.testing.assert_allclose(prof.model.B, fit.B, rtol=1e-8)
        np.testing.assert_array_equal(prof.model.C, fit.C)
        assert prof.name == name and "order" in prof.description and prof.limits == base.limits
        np.testing.assert_allclose(prof.model.A, np.kron(np.eye(2), A), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(prof.model.B, np.kron(np.eye(2), B), rtol=1e-6, atol=1e-9)
        assert prof.delay_s == pytest.approx(fit.delay_s, rel=1e-8, abs=0)
        if steps:
            pade = tmp_path / f"{name}_pade.toml"
            pade.write_text(profile_toml(fit, base, name, None, "steps", date="2025-01-01", pade=True))
            prof = load_vehicle(pade)
            assert prof.model.A.shape == (6, 6) and prof.delay_s == 0.0  # [p, v, w] per axis
            Ap, Bp, Cp = fit.pade_blocks()
            np.testing.assert_allclose(prof.model.A, np.kron(np.eye(2), Ap), rtol=1e-8)
            np.testing.assert_allclose(prof.model.B, np.kron(np.eye(2), Bp), rtol=1e-8)


def test_ardupilot_velocity_defaults_and_max_delay_reach_the_fit():
    """An ArduPilot velocity input searches the delay up to 1 s by default, others 0.5 s;
    ``max_delay_s`` overrides both. A 0.7 s delay is only found with the wider bound."""
    ardu = load_vehicle(ROOT / "vehicles" / "arducopter_velocity.toml")
    px4 = load_vehicle(ROOT / "vehicles" / "multirotor_velocity.toml")
    assert default_max_delay(ardu) == ARDUPILOT_MAX_DELAY_S == 1.0 and default_max_delay(px4) == MAX_DELAY_S == 0.5
    assert default_amplitude(ardu) == ARDUPILOT_VELOCITY_AMPLITUDE and 0.7 <= default_amplitude(ardu) <= 1.0
    A, B = np.array([[0, 1], [0, -2.0]]), np.array([[0], [2.0]])
    t, u, pos, vel = _uniform_flight(A, B, 35)  # 0.7 s
    flight = Flight(t_u=t, u=u, t=t, pos_ne=pos, vel_ne=vel, start_ne=np.zeros(2), t_start=0.0, t_end=t[-1],
                    max_distance_m=0.0, max_speed_m_s=0.0)
    fit = identify(ardu, flight, 1, True)
    assert fit.max_delay_s == 1.0 and abs(fit.delay_s - 0.7) < 0.014 and not fit.at_bound
    short = identify(px4, flight, 1, True)
    assert short.max_delay_s == 0.5 and short.at_bound and short.delay_s == pytest.approx(0.5)
    assert "--max-delay" in fit_text(short, px4, None, IdentifyPlan())
    assert abs(identify(px4, flight, 1, True, max_delay_s=0.9).delay_s - 0.7) < 0.014


def test_ardupilot_steps_move_one_axis_at_a_time_in_blocks():
    exc = Excitation("steps", 0.8, 60.0, max_distance_m=15.0, seed=2, dwell_s=ARDUPILOT_STEP_DWELL_S, one_axis=True)
    levels = np.array([exc(t, np.zeros(2)) for t in np.arange(0, 60, 0.02)])
    assert set(np.unique(levels)) <= {-0.8, 0.0, 0.8}
    assert np.all((levels[:, 0] == 0) | (levels[:, 1] == 0))  # never both axes
    changes = np.flatnonzero(np.any(np.diff(levels, axis=0) != 0, axis=1)) + 1
    runs = [levels[k] for k in np.r_[0, changes]]
    active = [int(np.argmax(np.abs(r))) if np.any(r) else -1 for r in runs]
    # blocks s, -s, 0 on north, then on east, ...
    assert active[:6] == [0, 0, -1, 1, 1, -1] and runs[1][0] == -runs[0][0] and runs[4][1] == -runs[3][1]
    dwell = np.diff(np.r_[0, changes]) * 0.02
    assert np.all((dwell > ARDUPILOT_STEP_DWELL_S[0] - 0.03) & (dwell < ARDUPILOT_STEP_DWELL_S[1] + 0.03))
    # off the start along the block's axis, the block's first level points back
    back = Excitation("steps", 0.8, 60.0, max_distance_m=15.0, seed=2, dwell_s=ARDUPILOT_STEP_DWELL_S, one_axis=True)
    assert back(0.0, np.array([3.0, 0.0]))[0] == -0.8


def test_ardupilot_velocity_return_pull_has_a_dead_zone():
    from gfmav.identify import _feedback

    np.testing.assert_array_equal(_feedback("velocity", np.array([7.0, -7.0]), np.zeros(2), 7.5), [0.0, 0.0])
    np.testing.assert_allclose(_feedback("velocity", np.array([8.5, -9.5]), np.zeros(2), 7.5), [-0.3, 0.6])
    np.testing.assert_allclose(_feedback("velocity", np.array([1.0, -2.0]), np.zeros(2)), [-0.3, 0.6])


def test_max_delay_beyond_what_a_profile_holds_is_one_line_and_exit_2(capsys, tmp_path):
    _one_line_error(capsys, ["identify", "arducopter_velocity", "--mavlink", "udpin:127.0.0.1:14999",
                             "--max-delay", "3", "--out", str(tmp_path / "x.toml")], "--max-delay must be in (0, 2] s")


def test_steps_return_towards_the_start():
    exc = Excitation("steps", 1.0, 60.0, max_distance_m=10.0, seed=3)
    far = np.array([RETURN_FRACTION * 10.0 + 0.5, -(RETURN_FRACTION * 10.0 + 0.5)])
    levels = np.array([exc(t, far) for t in np.arange(0, 60, 0.02)])
    assert set(np.unique(levels)) <= {-1.0, 1.0}
    # after each axis's first switch every level points back (north negative, east positive)
    first = [np.argmax(levels[:, j] != levels[0, j]) for j in range(2)]
    assert np.all(levels[first[0]:, 0] == -1.0) and np.all(levels[first[1]:, 1] == 1.0)
    near = Excitation("steps", 1.0, 60.0, max_distance_m=10.0, seed=3)
    lv = np.array([near(t, np.zeros(2)) for t in np.arange(0, 60, 0.02)])
    assert abs(lv.mean()) < 0.2 and (np.diff(lv[:, 0]) != 0).sum() > 30  # alternating
    assert np.all(near(61.0, np.zeros(2)) == 0)


def test_chirp_is_bounded_and_ramps_in_and_out():
    exc = Excitation("chirp", 0.5, 20.0, max_distance_m=10.0)
    s = np.array([exc(t, np.zeros(2)) for t in np.arange(0, 20.001, 0.01)])
    assert np.abs(s).max() <= 0.5 + 1e-12 and np.abs(s[0]).max() == 0 and np.abs(s[-1]).max() < 1e-9
    assert np.corrcoef(s[:, 0], s[:, 1])[0, 1] < 0.2


def _one_line_error(capsys, argv: list[str], expected: str) -> None:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("gfmav: error:") and expected in err, err


def test_nonexistent_profile_is_one_line_and_exit_2(capsys, tmp_path):
    _one_line_error(capsys, ["identify", str(tmp_path / "nope.toml"), "--mavlink", "udpin:127.0.0.1:14999"],
                    "nope.toml")


def test_order_3_is_one_line_and_exit_2(capsys, tmp_path):
    _one_line_error(capsys, ["identify", "multirotor_velocity", "--mavlink", "udpin:127.0.0.1:14999",
                             "--order", "3", "--out", str(tmp_path / "x.toml")], "--order must be 1 or 2, got 3")


def test_amplitude_beyond_the_limit_is_one_line_and_exit_2(capsys, tmp_path):
    _one_line_error(capsys, ["identify", "multirotor_attitude", "--mavlink", "udpin:127.0.0.1:14999",
                             "--amplitude", "0.5", "--out", str(tmp_path / "x.toml")],
                    "--amplitude must be in (0, 0.35] rad")


def test_existing_output_is_not_replaced_without_force(capsys, tmp_path):
    out = tmp_path / "x.toml"
    out.write_text("keep")
    _one_line_error(capsys, ["identify", "multirotor_velocity", "--mavlink", "udpin:127.0.0.1:14999",
                             "--out", str(out)], "exists (--force replaces it)")
    assert out.read_text() == "keep"


def test_url_nobody_answers_is_one_line_and_exit_2(capsys, tmp_path):
    port = free_udp_base(1)
    _one_line_error(capsys, ["identify", "multirotor_velocity", "--mavlink", f"udpin:127.0.0.1:{port}",
                             "--timeout", "1", "--out", str(tmp_path / "x.toml")], "no heartbeat")
    assert not (tmp_path / "x.toml").exists()


def test_the_clock_line_follows_a_vehicle_clock_that_drifts():
    """PX4 SIH's clock drifted 0.38 s against the wall clock over a 40 s flight: the map from
    vehicle to wall time is a line under every sample's reception, within 2 ms of the truth
    (one offset would be 0.4 s off at the end)."""
    from gfmav.identify import clock_map

    rng = np.random.default_rng(3)
    tv = np.arange(0.0, 40.0, 0.02) + 100.0
    wall = 5000.0 + 1.0095 * tv                             # the vehicle's clock 0.95 % slow
    latency = 0.001 + rng.exponential(0.004, tv.size)       # never negative, mostly small
    to_wall = clock_map(tv, wall + latency)
    err = np.array([to_wall(t) for t in tv]) - wall
    assert np.all(err <= latency + 1e-9)                    # under every reception
    assert np.abs(err).max() < 0.002, np.abs(err).max()
    one_offset = (wall + latency - tv).min() + tv - wall
    assert np.abs(one_offset).max() > 0.3


def test_a_late_heartbeat_with_fresh_telemetry_is_not_a_lost_vehicle():
    """The excitation's check follows the agents' rule: with telemetry fresh, a heartbeat
    some seconds late (a loaded host: a CI run aborted with "lost for 0.0 s" on one) is not
    a lost vehicle; a heartbeat silent for HEARTBEAT_LOST_S is."""
    from types import SimpleNamespace

    from gfmav.identify import _Abort, _Streamer
    from gfmav.runtime.lifecycle import HEARTBEAT_LOST_S

    now = 1000.0
    hb = {"age": 3.0}
    v = SimpleNamespace(alive=False, heartbeat_age=lambda t: hb["age"])
    plan = SimpleNamespace(max_distance_m=10.0, max_speed_m_s=3.0)
    streamer = _Streamer(v, None, load_vehicle("arducopter_velocity"), plan, None,
                         np.zeros(2), 10.0)
    fresh = SimpleNamespace(t_rx=now - 0.05, pos_ne=np.array([0.5, 0.0]), vel_ne=np.array([0.3, 0.0]))
    streamer._check(fresh, now)                               # 3 s late: flies on
    hb["age"] = HEARTBEAT_LOST_S + 0.5
    with pytest.raises(_Abort, match=r"heartbeat lost for 10.5 s .*telemetry still arrives"):
        streamer._check(fresh, now)
    stale = SimpleNamespace(t_rx=now - 0.8, pos_ne=np.zeros(2), vel_ne=np.zeros(2))
    with pytest.raises(_Abort, match=r"telemetry lost for 0.8 s"):
        streamer._check(stale, now)
