"""The crossing matrix: follower starts that make the followers of a group cross each other,
shared by the twin's, the stub's and the SITL tier's tests of the braking barrier
(``docs/barrier.md``)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from gfmav.mission import Mission
from tests.toml_dump import dump

CASES = ("headon", "swap", "line")
RANDOM_STARTS = 10
RANDOM_SPREAD_M = 8.0
MIN_START_GAP_M = 2.5


def starts(m: Mission, case: str, seed: int = 0) -> list[np.ndarray]:
    """Follower states at rest (or as shipped) for one case, in ``m.followers``' order.

    - ``headon``: each follower at the other's formation slot at ``t = 0``: the two fly
      straight at each other;
    - ``swap``: the shipped starts of the group's followers exchanged;
    - ``line``: on the line through the leader across the slots, 3 m apart, each on the
      side of the other's slot (they must pass each other from 3 m);
    - ``random``: uniform within 8 m of the leader, every pair at least 2.5 m apart (``seed``).
    """
    lead = {a.group: np.asarray(a.x0, float) for a in m.leaders}
    x = {a.id: np.asarray(a.x0, float).copy() for a in m.followers}
    rng = np.random.default_rng(seed)
    by_group: dict[str, list] = {}
    for a in m.followers:
        by_group.setdefault(a.group, []).append(a)
    for g, fs in by_group.items():
        L = lead[g]
        slots = [L + f.formation.h(0.0) for f in fs]
        n = len(fs)
        for k, f in enumerate(fs):
            other = slots[(k + 1) % n]
            if case == "headon":
                x[f.id] = np.array([other[0], 0.0, other[2], 0.0])
            elif case == "swap":
                x[f.id] = np.asarray(fs[(k + 1) % n].x0, float).copy()
            elif case == "line":
                away = other[[0, 2]] - L[[0, 2]]
                away = away / np.linalg.norm(away)
                p = L[[0, 2]] + 1.5 * away
                x[f.id] = np.array([p[0], 0.0, p[1], 0.0])
        if case == "random":
            while True:
                pts = [L[[0, 2]] + rng.uniform(-RANDOM_SPREAD_M, RANDOM_SPREAD_M, 2) for _ in fs]
                if all(np.linalg.norm(p - q) >= MIN_START_GAP_M
                       for i, p in enumerate(pts) for q in pts[i + 1:]):
                    break
            for f, p in zip(fs, pts, strict=True):
                x[f.id] = np.array([p[0], 0.0, p[1], 0.0])
    return [x[a.id] for a in m.followers]


def closest_by_group(run) -> dict[str, float]:
    """The closest approach of any two followers of a group over the run, m (in three
    dimensions when they flew altitude slots)."""
    from gfmav.run import VERTICAL

    out = {}
    pos = run.y
    if run.extra.get(VERTICAL):
        pos = np.concatenate([run.y, run.follower_alt_m[:, :, None]], axis=2)
    for g in sorted(set(run.follower_group)):
        idx = [k for k, gg in enumerate(run.follower_group) if gg == g]
        best = np.inf
        for i in range(len(idx)):
            for j in range(i + 1, len(idx)):
                D = np.linalg.norm(pos[:, idx[i]] - pos[:, idx[j]], axis=1)
                if np.isfinite(D).any():
                    best = min(best, float(np.nanmin(D)))
        out[g] = best
    return out


def mission_with_starts(path: Path, m: Mission, x0: list[np.ndarray], out: Path,
                        barrier: str | None = None, vertical: str | None = None) -> Path:
    """A copy of the mission file ``path`` with the followers' ``x0`` replaced (for the
    tiers that boot vehicles at the mission's starts, and whose agents read the file), and
    ``[safety] barrier`` and ``vertical`` set when given."""
    text = path.read_text()
    for key, value in (("barrier", barrier), ("vertical", vertical)):
        if value is not None:
            text, n = re.subn(r"^\[safety\]\n", f'[safety]\n{key} = "{value}"\n', text,
                              flags=re.M)
            assert n == 1
    for a, x in zip(m.followers, x0, strict=True):
        block = re.compile(r'(\[\[followers\]\]\s*\nid = "' + re.escape(a.id) + r'"[^\[]*?x0 = )\[[^\]]*\]')
        text, n = block.subn(lambda mt, x=x: mt.group(1) + "[" + ", ".join(f"{v:.4f}" for v in x) + "]", text)
        assert n == 1, a.id
    out.write_text(text)
    return out


def fleet_mission(path: Path, cases: list[tuple[str, int]], out: Path,
                  barrier: str | None = None) -> Path:
    """One mission holding a copy of every group of the mission ``path`` per ``(case, seed)``:
    the same leaders (groups never interact: their pairs and edges stay within the group),
    the followers at that case's starts, ids suffixed ``_<case><seed>``; for flying the
    whole crossing matrix in one lockstep run of hosted agents."""
    import tomllib

    from gfmav.mission import load_mission

    doc = tomllib.loads(path.read_text())
    m = load_mission(path)
    new = {k: v for k, v in doc.items() if k not in ("groups", "leaders", "followers", "topology")}
    new["name"] = f"{doc['name']}_fleet"
    if barrier is not None:
        new["safety"] = dict(new["safety"], barrier=barrier)
    groups, leaders, followers = [], [], []
    edges, pinning = [], {}
    for case, seed in cases:
        tag = f"_{case}{seed}"
        x0 = {a.id: x for a, x in zip(m.followers, starts(m, case, seed), strict=True)}
        groups += [dict(g, id=g["id"] + tag) for g in doc["groups"]]
        leaders += [dict(a, id=a["id"] + tag, group=a["group"] + tag) for a in doc["leaders"]]
        followers += [dict(a, id=a["id"] + tag, group=a["group"] + tag,
                           x0=[round(float(v), 4) for v in x0[a["id"]]]) for a in doc["followers"]]
        edges += [[i + tag, j + tag] for i, j in doc["topology"]["edges"]]
        pinning |= {k + tag: w for k, w in doc["topology"]["pinning"].items()}
    new.update(groups=groups, leaders=leaders, followers=followers,
               topology={"edges": edges, "pinning": pinning})
    out.write_text(dump(new))
    return out


def group_of_copy(group: str) -> tuple[str, str]:
    """``("A", "random3")`` for the group ``A_random3`` of :func:`fleet_mission`."""
    g, _, tag = group.rpartition("_")
    return g, tag
