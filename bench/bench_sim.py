"""Benchmark of the offline simulator against a plain reference, measured in the same run.

1. The default mission (SPEC §2) with law (21) and law (5): ``gfmav.sim.simulate`` against
   ``bench/reference_sim.py`` (a per-agent Python right-hand side integrated by
   ``scipy.integrate.solve_ivp`` with its default RK45 at rtol 1e-8, atol 1e-10). Both calls
   are timed whole (setup, integration and the sampled run at 50 Hz), best of several,
   interleaved. Their metrics must agree to within 1 % (final errors, per-group minimum and
   maximum distances; errors at round-off level, below 1e-9, count as equal), and the number
   of safety violations exactly; otherwise the script exits with status 1.
2. Scaling: generated missions up to 1,000 followers (10 groups of 100 on rotating rings,
   the paper's two follower models alternating, ring topologies pinned at every 5th
   follower, same-group potential fields: 49,500 pairs), a short horizon; wall time per
   simulated second and per right-hand-side evaluation, and memory; one right-hand side of
   the 1,000-follower mission against the per-agent reference.

3. End to end, as a user runs it (a fresh process each, best of several, interleaved):
   ``gfmav simulate --json`` on the default mission (recordings and figures included),
   the same with ``--no-figures``, and without ``--json``, against the reference as a
   script (``bench/reference_sim.py``: both laws, metrics printed); times, ratios and both
   metrics side by side. Then ``gfmav simulate`` on generated missions of 1,000 followers
   (40 s) and 10,000 followers (10 s): wall time, peak memory of the process, and its
   phases (``timings.json``: simulation, recording, metrics, figures) on separate lines,
   with the recording's size per follower-second.

Run: ``.venv/bin/python bench/bench_sim.py`` (about 10 minutes; ``--quick`` skips the
10,000-follower run, about 3 minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference_sim import ReferenceLoop, reference_simulate  # noqa: E402

from gfmav.core.design import Design, Problem, design  # noqa: E402
from gfmav.core.graph import Topology, check_topology  # noqa: E402
from gfmav.metrics import metrics  # noqa: E402
from gfmav.mission import load_mission  # noqa: E402
from gfmav.sim import ClosedLoop, SimOptions, simulate  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
AGREE_REL = 0.01
ROUNDOFF = 1e-9


def _flat(m: dict) -> dict:
    out = {k: m[k] for k in ("final_tracking_error_max", "leader_observer_error_final_max",
                             "state_observer_error_final_max")}
    for g, v in m["groups"].items():
        out[f"group {g} min_distance"] = v["min_distance"]
        out[f"group {g} max_distance"] = v["max_distance"]
    out["safety_violations"] = m["safety_violations"]
    return out


def _agree(a, b, key: str) -> bool:
    if key == "safety_violations" or a is None or b is None:
        return a == b
    return abs(a - b) <= AGREE_REL * max(abs(a), abs(b)) or max(abs(a), abs(b)) < ROUNDOFF


def _best(fn, repeats: int):
    best, out = math.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def bench_default(repeats: int, ref_repeats: int) -> bool:
    mission = load_mission()
    d = design(mission.problem())
    print("Default mission (SPEC §2), 40 s, samples at 50 Hz; best of "
          f"{repeats} (gfmav) and {ref_repeats} (reference) runs, interleaved")
    rows, ok = [], True
    details = []
    for safety in (True, False):
        simulate(mission, d, safety=safety)  # warm-up (imports, caches)
        t_g, t_r, t_ri = math.inf, math.inf, math.inf
        for k in range(max(repeats, ref_repeats)):
            if k < repeats:
                tg, run_g = _best(lambda s=safety: simulate(mission, d, safety=s), 1)
                t_g = min(t_g, tg)
            if k < ref_repeats:
                tr, run_r = _best(lambda s=safety: reference_simulate(mission, d, safety=s), 1)
                t_r, t_ri = min(t_r, tr), min(t_ri, run_r.extra["integrate_s"])
        mg, mr = _flat(metrics(run_g)), _flat(metrics(run_r))
        agree = {k: _agree(mg[k], mr[k], k) for k in mg}
        # for the record: DOP853 at the reference's tolerances (not part of the verdict)
        loose = simulate(mission, d, safety=safety, options=SimOptions(rtol=1e-8, atol=1e-10))
        ml = _flat(metrics(loose))
        off = [f"{k} {ml[k]:.3g} vs {mr[k]:.3g}" for k in ml if not _agree(ml[k], mr[k], k)]
        loose_note = ("gfmav at rtol 1e-8, atol 1e-10 (" f"{loose.extra['nfev']} RHS): "
                      + ("; ".join(off) if off else "agrees too"))
        ok &= all(agree.values())
        law = "law (21), safety" if safety else "law (5), no safety"
        rows.append((law, t_g, run_g.extra["nfev"], t_r, run_r.extra["nfev"], t_r / t_g,
                     t_ri / t_g, all(agree.values())))
        details.append((law, mg, mr, agree, loose_note))
    print(f"{'':20} {'gfmav s':>9} {'RHS':>6} {'reference s':>12} {'RHS':>6} {'ratio':>7} "
          f"{'ratio*':>7}  metrics")
    for law, tg, ng, tr, nr, ratio, ratio_i, agree in rows:
        print(f"{law:20} {tg:9.4f} {ng:6d} {tr:12.4f} {nr:6d} {ratio:6.1f}x {ratio_i:6.1f}x  "
              f"{'agree' if agree else 'DISAGREE'}")
    print("ratio = reference / gfmav, whole calls; ratio* = the reference's integration alone "
          "against the whole gfmav call")
    print("gfmav: DOP853 rtol 1e-9 atol 1e-11 (SimOptions defaults); reference: RK45 rtol 1e-8 "
          "atol 1e-10")
    for law, mg, mr, agree, loose_note in details:
        print(f"\n{law}: {'metric':34} {'gfmav':>22} {'reference':>22}  rel. diff")
        for k in mg:
            a, b = mg[k], mr[k]
            rel = 0.0 if a == b else abs(a - b) / max(abs(a), abs(b))
            mark = "" if agree[k] else "  <-- more than 1 %"
            if agree[k] and a != b and isinstance(a, float) and max(abs(a), abs(b)) < ROUNDOFF:
                mark = "  (both at round-off)"
            print(f"{'':20} {k:34} {a!s:>22} {b!s:>22}  {rel:.1e}{mark}")
        print(f"{'':20} {loose_note}")
    return ok


# ---------------------------------------------------------------------------- scaling

def scaling_mission_toml(groups: int = 10, per_group: int = 100, radius_m: float = 20.0,
                         rate_rad_s: float = 0.5, pin_every: int = 5, horizon_s: float = 2.0,
                         seed: int = 7) -> str:
    """A mission file: ``groups`` leaders holding station at the origin (groups are stacked in
    altitude), each with ``per_group`` followers on a rotating ring of ``radius_m``, started
    on their slots with the ring's velocity (±0.1 perturbations); undirected rings, every
    ``pin_every``-th follower pinned; the paper's safety distances, same-group pairs."""
    rng = np.random.default_rng(seed)
    out = ['name = "scaling"', f"horizon_s = {horizon_s}", "[leader_model]",
           "A0 = { kron_eye = 2, block = [[0, 1], [-1, 0]] }",
           "C0 = { kron_eye = 2, block = [[1, 0]] }"]
    for g in range(groups):
        out += ["[[groups]]", f'id = "g{g}"', f"altitude_m = {10 + 5 * g}",
                f'formation = {{ kind = "rotating_polygon", radius_m = {radius_m}, '
                f"rate_rad_s = {rate_rad_s} }}"]
    for g in range(groups):
        out += ["[[leaders]]", f'id = "L{g}"', f'group = "g{g}"', "x0 = [0.0, 0.0, 0.0, 0.0]",
                f"altitude_m = {8 + 5 * g}"]
    edges, pins = [], []
    r, w = radius_m, rate_rad_s
    for g in range(groups):
        for k in range(per_group):
            phi = 2 * math.pi * k / per_group
            h = np.array([r * math.sin(phi), r * w * math.cos(phi), r * math.cos(phi),
                          -r * w * math.sin(phi)])
            x0 = h + rng.uniform(-0.1, 0.1, 4)
            vehicle = "paper_follower_a" if k % 2 == 0 else "paper_follower_b"
            out += ["[[followers]]", f'id = "f{g}_{k}"', f'group = "g{g}"',
                    f'vehicle = "{vehicle}"', f"x0 = [{', '.join(f'{v:.6f}' for v in x0)}]"]
            edges.append(f'["f{g}_{k}", "f{g}_{(k + 1) % per_group}"]')
            if k % pin_every == 0:
                pins.append(f'"f{g}_{k}" = 1.0')
    out += ["[topology]", f"edges = [{', '.join(edges)}]", "[topology.pinning]", *pins]
    out += ["[safety]", 'pairs = "group"', "D_CA_min = 0.65", "D_CA_max = 1.0",
            "D_CA_max_exp = 1.1", "k_CA = 3e-6", "v_CA = 5", "D_CM_max = 55.0",
            "D_CM_min = 50.0", "D_CM_min_exp = 40.0", "k_CM = 0.01", "v_CM = 3"]
    return "\n".join(out) + "\n"


def replicated_design(mission) -> Design:
    """Algorithm 1 once per distinct follower (model and gains), Step 4 on the whole graph.

    The gains of Steps 1-3, 5 and 6 depend only on a follower's model and given gains, and
    every ring here is feasible (SPEC §3.5); ``design()`` would redo them per follower,
    including its 4001-sample check of Eq. (6), about a minute for 1,000 followers, and the
    design is not what this benchmark measures.
    """
    prob = mission.problem()

    def key(f):
        return tuple(None if a is None else np.asarray(a).tobytes()
                     for a in (f.model.A, f.model.B, f.model.C, f.K1, f.L0, f.lqr_Q, f.lqr_R))

    proto = {}
    for f in prob.followers:
        proto.setdefault(key(f), f)
    fs = list(proto.values())
    n = len(fs)
    small = design(Problem(A0=prob.A0, C0=prob.C0, Q=prob.Q, horizon_s=prob.horizon_s,
                           followers=fs, topology=Topology(np.zeros((n, n)), np.ones(n),
                                                           np.zeros(n, dtype=int))))
    gains = dict(zip(proto, small.followers, strict=True))
    followers = [dataclasses.replace(gains[key(f)], id=f.id) for f in prob.followers]
    lam = check_topology(prob.topology, [f.id for f in prob.followers])
    return Design(A0=small.A0, C0=small.C0, Q=small.Q, lambda_min=lam, mu=1.0 / (2.0 * lam),
                  P0=small.P0, K0=small.K0, followers=followers, topology=prob.topology,
                  L_F=prob.topology.laplacian())


def _vm_kb(name: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(name + ":"):
            return int(line.split()[1])
    return -1


def _reset_peak_rss() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _scaling_mission(groups: int, per_group: int, horizon_s: float):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shutil.copytree(ROOT / "vehicles", tmp / "vehicles")
        path = tmp / "scaling.toml"
        path.write_text(scaling_mission_toml(groups, per_group, horizon_s=horizon_s))
        mission = load_mission(path)
    return mission, replicated_design(mission)


def bench_scaling(groups: int, sizes: list[int], horizon_s: float) -> None:
    print(f"\nScaling: {groups} groups of n followers on rotating rings (radius 20 m, "
          f"0.5 rad/s), {horizon_s:g} s, law (21), samples at 50 Hz")
    print(f"{'followers':>9} {'states':>7} {'pairs':>7} {'steps':>5} {'RHS':>5} {'call s':>7} "
          f"{'s/sim s':>8} {'ms/RHS':>7} {'rebuilds':>8} {'peak RSS MiB':>13}")
    for per_group in sizes:
        mission, d = _scaling_mission(groups, per_group, horizon_s)
        M = len(mission.followers)
        simulate(mission, d, safety=True, t_end=0.05)  # warm-up
        rss0 = _vm_kb("VmRSS")
        reset = _reset_peak_rss()
        t = time.perf_counter()
        run = simulate(mission, d, safety=True)
        wall = time.perf_counter() - t
        hwm = _vm_kb("VmHWM")
        e = run.extra
        rss = f"{hwm / 1024:.0f} (+{(hwm - rss0) / 1024:.0f})" if reset else f"{hwm / 1024:.0f}"
        print(f"{M:9d} {12 * M + 4 * groups:7d} {len(run.pairs):7d} {e['steps']:5d} "
              f"{e['nfev']:5d} {wall:7.3f} {wall / horizon_s:8.3f} "
              f"{run.wall_time_s / e['nfev'] * 1e3:7.3f} {e.get('pair_list_rebuilds', 0):8d} "
              f"{rss:>13}")
    print("call s: the whole simulate() call; s/sim s: call s per simulated second; ms/RHS: "
          "integration time per right-hand-side evaluation, stepper included; peak RSS: of the "
          "process during the call (+ above its size before)")
    tracemalloc.start()
    simulate(mission, d, safety=True)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    m = metrics(run)
    dmin = min(g["min_distance"] for g in m["groups"].values())
    dmax = max(g["max_distance"] for g in m["groups"].values())
    print(f"{M} followers: tracemalloc peak of the call {peak / 2**20:.0f} MiB; pair distances "
          f"over the run: min {dmin:.3f} m, max {dmax:.3f} m; "
          f"{m['safety_violations']} safety violations")
    # one right-hand side at the initial state, against the per-agent reference
    loop, ref = ClosedLoop(mission, d, True), ReferenceLoop(mission, d, True)
    z0 = loop.initial_state()
    np.testing.assert_allclose(loop(0.0, z0), ref(0.0, z0), rtol=1e-9, atol=1e-9)
    t_g, _ = _best(lambda: loop(0.0, z0), 20)
    t_r, _ = _best(lambda: ref(0.0, z0), 3)
    print(f"{M} followers, one RHS evaluation at t = 0 (outside the stepper): gfmav "
          f"{t_g * 1e3:.3f} ms, reference {t_r * 1e3:.1f} ms ({t_r / t_g:.0f}x)")


# ---------------------------------------------------------------------------- end to end

def _run_peak(cmd: list[str], cwd: Path) -> tuple[float, int, str]:
    """As :func:`_timed`, with the peak memory read from the child's own rusage."""
    t = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    # the child's rusage is only ours once we reap it ourselves
    out = p.stdout.read()
    err = p.stderr.read()
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t
    if p.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}): {err.decode()[-2000:]}")
    return wall, usage.ru_maxrss, out.decode()


def bench_end_to_end(repeats: int) -> bool:
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cmds = {
            "gfmav simulate --json": [py, "-m", "gfmav", "simulate", "--json", "--out",
                                      str(tmp / "a")],
            "gfmav simulate --json --no-figures": [py, "-m", "gfmav", "simulate", "--json",
                                                   "--no-figures", "--out", str(tmp / "b")],
            "gfmav simulate": [py, "-m", "gfmav", "simulate", "--out", str(tmp / "c")],
            "reference script": [py, str(ROOT / "bench" / "reference_sim.py")],
        }
        best = {k: math.inf for k in cmds}
        outs = {}
        for _ in range(repeats):
            for k, c in cmds.items():
                wall, _, out = _run_peak(c, ROOT)
                best[k], outs[k] = min(best[k], wall), out
        timings = json.loads((tmp / "a" / "timings.json").read_text())
    ref = best["reference script"]
    print(f"\nEnd to end on the default mission, a fresh process each (best of {repeats}, "
          "interleaved); both laws in every command")
    for k, v in best.items():
        ratio = "" if k == "reference script" else f"  {ref / v:5.1f}x faster than the reference"
        print(f"  {k:36} {v:7.3f} s{ratio}")
    print("  gfmav simulate --json phases (timings.json, s): "
          + ", ".join(f"{k[:-2]} {v:.3f}" for k, v in timings.items() if k.endswith("_s") and "bytes" not in k))
    mg = _flat(json.loads(outs["gfmav simulate --json"].strip().splitlines()[-1]))
    mr = _flat(json.loads(outs["reference script"].strip().splitlines()[-1]))
    print(f"  {'metric':34} {'gfmav simulate':>22} {'reference script':>22}")
    ok = True
    for k in mg:
        agree = _agree(mg[k], mr[k], k)
        ok &= agree
        print(f"  {k:34} {mg[k]!s:>22} {mr[k]!s:>22}{'' if agree else '  <-- more than 1 %'}")
    return ok


def bench_large(groups: int, per_group: int, t_end: float) -> None:
    """``gfmav simulate`` on a generated mission, as a user runs it, with its phases."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shutil.copytree(ROOT / "vehicles", tmp / "vehicles")
        path = tmp / "large.toml"
        path.write_text(scaling_mission_toml(groups, per_group, horizon_s=t_end))
        wall, peak_kib, out = _run_peak([sys.executable, "-m", "gfmav", "simulate", str(path),
                                         "--json", "--out", str(tmp / "run")], ROOT)
        tm = json.loads((tmp / "run" / "timings.json").read_text())
        m = json.loads(out.strip().splitlines()[-1])
        figures = len(list((tmp / "run").glob("*.png")))
    M = groups * per_group
    print(f"\n{M:,} followers ({groups} groups of {per_group}) x {t_end:g} s, "
          f"gfmav simulate --json end to end: {wall:.1f} s, peak memory {peak_kib / 2**20:.2f} GiB "
          f"(the process; figure workers are forks sharing its pages)")
    print(f"  design {tm['design_s']:.2f} s | simulation {tm['simulate_s']:.2f} s | counterpart "
          f"(law 5) {tm['counterpart_s']:.2f} s")
    print(f"  recording {tm['record_s']:.2f} s (both runs; "
          f"{tm['record_s'] / wall * 100:.1f} % of the command), "
          f"{tm['recording_bytes'] / 2**20:.1f} MiB, {tm['recording_bytes_per_follower_s']:.0f} "
          f"bytes per follower-second")
    print(f"  metrics {tm['metrics_s']:.2f} s | figures: {figures} files, "
          f"{tm['figures_wait_s']:.2f} s waited after the recording (drawn meanwhile)")
    print(f"  final tracking error {m['final_tracking_error_max']:.3g} m, "
          f"{m['safety_violations']} safety violations")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="gfmav runs per law (best is kept)")
    ap.add_argument("--ref-repeats", type=int, default=3, help="reference runs per law")
    ap.add_argument("--groups", type=int, default=10)
    ap.add_argument("--per-group", type=str, default="10,30,100",
                    help="followers per group, a comma-separated sweep (default 10,30,100)")
    ap.add_argument("--horizon", type=float, default=2.0, help="scaling horizon, s")
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--e2e-repeats", type=int, default=3, help="end-to-end runs per command")
    ap.add_argument("--quick", action="store_true", help="skip the 10,000-follower run")
    args = ap.parse_args(argv)
    ok = bench_default(args.repeats, args.ref_repeats)
    if not args.no_scaling:
        bench_scaling(args.groups, [int(v) for v in args.per_group.split(",")], args.horizon)
    ok &= bench_end_to_end(args.e2e_repeats)
    bench_large(10, 100, 40.0)
    if not args.quick:
        bench_large(100, 100, 10.0)
    if not ok:
        print("\nFAIL: gfmav and the reference disagree by more than 1 %", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
