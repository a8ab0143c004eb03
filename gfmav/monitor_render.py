"""The dashboard of ``gfmav monitor``: a :func:`gfmav.monitor_snapshot.snapshot` drawn as a
rich renderable (:func:`render`), a title line, the agents table and the groups table.

Imports rich (deferred) and nothing of gfmav: it reads a snapshot, as returned or as read
back from its JSON.
"""

from __future__ import annotations

from collections.abc import Mapping

_HEARTBEAT_WARN_S = 2.0  # the runtime reports a vehicle lost past this (HEARTBEAT_TIMEOUT_S)
_NEIGHBOUR_WARN_S = 0.5  # a neighbour's state is stale past this (bus DEFAULT_MAX_AGE_S)
_CONNECTED_EPS = 1e-9


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "—" if v is None else f"{v:{fmt}}"


def render(snap: Mapping, note: str | None = None):
    """The dashboard of a :func:`snapshot`, as a rich renderable.

    Parameters
    ----------
    snap : mapping
        A snapshot as :func:`snapshot` returns it (or as read back from its JSON).
    note : str, optional
        Extra text for the title line (e.g. where the monitor records).

    Returns
    -------
    rich.console.Group
        A title line, the agents table and the groups table (or "waiting for agents").
    """
    from rich import box
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    lim = snap.get("limits") or {}
    ca, cm = lim.get("D_CA_min"), lim.get("D_CM_max")
    agents, groups = snap["agents"], snap["groups"]
    counts = {s: sum(r["status"] == s for r in agents.values())
              for s in ("live", "waiting", "silent")}
    title = Text.assemble(
        ("gfmav monitor", "bold"), f"  mission {snap['mission']}  ",
        f"{len(agents)} agents: ", (f"{counts['live']} live", "green"), ", ",
        (f"{counts['waiting']} waiting", "yellow"), ", ", (f"{counts['silent']} silent", "red"),
        "  malformed ", (str(snap["malformed"]), "red" if snap["malformed"] else ""),
        f"  safe band [{_num(ca, 'g')}, {_num(cm, 'g')}] m" if ca is not None or cm is not None
        else "  safe band unknown",
        f"  {note}" if note else "",
    )
    if not agents:
        return Group(title, Text("waiting for agents…", style="yellow"))

    # Identity and status columns keep their width on a narrow terminal; figures shrink.
    t = Table(title="agents", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False,
              show_edge=False, collapse_padding=True)
    for name, just, least in (("agent", "left", 5), ("role", "left", 8), ("group", "left", 5),
                              ("status", "left", 12), ("mode", "left", 4),
                              ("arm", "center", 3), ("deg", "center", 3),
                              ("hb s", "right", 4), ("nbr s", "right", 4),
                              ("loop Hz", "right", 4), ("track m", "right", 4),
                              ("ldr obs", "right", 4), ("st obs", "right", 4),
                              ("near m", "right", 4), ("safety", "right", 3),
                              ("alt m", "right", 4)):
        t.add_column(name, justify=just, no_wrap=True, min_width=least)
    for aid, r in agents.items():
        status = r["status"]
        age = r["age_s"]
        if status == "live":
            st = Text("LIVE", "green")
        elif status == "waiting":
            st = Text("WAITING", "yellow")
        else:
            st = Text("SILENT " + ("never" if age is None else f"{age:.1f}s"), "bold red")
        hb, nb, near = r["heartbeat_age_s"], r["neighbour_age_max_s"], r["nearest_distance_m"]

        def flag(v, bad: bool, fmt: str = ".2f") -> Text:
            return Text(_num(v, fmt), "red" if v is not None and bad else "")

        t.add_row(
            # Text, not str: role, group and mode are free text from the network, which a
            # str cell would parse as rich markup.
            Text(aid), Text(r["role"] or "?"), Text(r["group"] or "?"), st,
            Text(r["mode"] or "—") if not r.get("warning") else
            Text(f"{r['mode'] or '—'}: {r['warning']}", "bold red"),
            "—" if r["armed"] is None else ("yes" if r["armed"] else "no"),
            Text("—") if r["degraded"] is None else
            (Text("YES", "yellow") if r["degraded"] else Text("no")),
            flag(hb, hb is not None and hb > _HEARTBEAT_WARN_S),
            flag(nb, nb is not None and nb > _NEIGHBOUR_WARN_S),
            _num(r["loop_rate_hz"], ".1f"), _num(r["tracking_error_m"]),
            _num(r["leader_observer_error"], ".3f"), _num(r["state_observer_error"], ".3f"),
            flag(near, near is not None and ca is not None and near < ca),
            flag(r["safety_events"], bool(r["safety_events"]), "d"),
            _num(r["alt_m"], ".1f"),
            style="dim" if status == "silent" else None,
        )

    g = Table(title="groups", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False,
              show_edge=False, collapse_padding=True)
    for name in ("group", "followers live", "min dist m", "max dist m", "band m", "λ2"):
        g.add_column(name, justify="left" if name == "group" else "right", no_wrap=True)
    for gid, r in groups.items():
        lo, hi, lam = r["min_distance"], r["max_distance"], r["lambda2"]
        g.add_row(
            Text(gid), f"{r['live_followers']}/{r['followers']}",
            Text(_num(lo), "bold red" if lo is not None and ca is not None and lo < ca else "green"
                 if lo is not None and ca is not None else ""),
            Text(_num(hi), "bold red" if hi is not None and cm is not None and hi > cm else "green"
                 if hi is not None and cm is not None else ""),
            f"[{_num(ca, 'g')}, {_num(cm, 'g')}]",
            Text(_num(lam, ".3f"), "" if lam is None else
                 ("bold red" if lam <= _CONNECTED_EPS else "green")),
        )
    return Group(title, t, g)
