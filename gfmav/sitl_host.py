"""What ``gfmav sitl`` needs of this host: where the SITL builds are (ArduCopter's binary and
its parameter defaults, PX4's ``run_instance.sh`` and a ``bin/`` PX4 can start from), the
ports each kind of instance binds, PX4's host-wide instance lock, and whether ports are free.

Imports the standard library and :mod:`gfmav.errors` only: the launch plan
(:mod:`gfmav.sitl_plan`), the fleet (:mod:`gfmav.sitl_fleet`) and :mod:`gfmav.sitl` import it.
"""

from __future__ import annotations

import os
import shutil
import socket
from collections.abc import Iterable
from pathlib import Path

from gfmav.errors import GfmavError

ENV_BINARY = "GFMAV_SITL"
"""Environment variable naming the ``arducopter`` SITL binary."""


def _repo_root() -> Path:
    return Path(__file__).resolve().parent.parent


def _shared_sitl(name: str, usable) -> tuple[Path | None, list[Path]]:
    """``shared/sitl/<name>`` beside (``../``) or inside the current folder or the repository:
    the first that ``usable`` accepts (None if none), and every place looked at."""
    looked: list[Path] = []
    for base in (Path.cwd(), _repo_root()):
        for rel in (f"../shared/sitl/{name}", f"shared/sitl/{name}"):
            p = (base / rel).resolve()
            if p not in looked:
                looked.append(p)
            if usable(p):
                return p, looked
    return None, looked


def find_binary(explicit: str | os.PathLike | None = None) -> Path:
    """The ``arducopter`` SITL binary: ``explicit``, ``$GFMAV_SITL``, ``../shared/sitl/arducopter``
    from the current folder or the repository, ``arducopter`` on ``PATH``.

    Raises
    ------
    GfmavError
        Not found, or not an executable file (one line).
    """
    def check(path: Path, origin: str) -> Path:
        if not path.is_file():
            raise GfmavError(f"ArduCopter SITL binary {path} ({origin}) not found")
        if not os.access(path, os.X_OK):
            raise GfmavError(f"ArduCopter SITL binary {path} ({origin}) is not executable")
        return path.resolve()

    if explicit is not None:
        return check(Path(explicit), "--binary")
    env = os.environ.get(ENV_BINARY)
    if env:
        return check(Path(env), f"${ENV_BINARY}")
    found, looked = _shared_sitl("arducopter", lambda p: p.is_file() and os.access(p, os.X_OK))
    if found is not None:
        return found
    on_path = shutil.which("arducopter")
    if on_path:
        return Path(on_path).resolve()
    raise GfmavError(f"no ArduCopter SITL binary found (looked in {', '.join(map(str, looked))} and "
                     f"PATH); give --binary or set ${ENV_BINARY}")


def find_defaults(binary: Path, explicit: str | os.PathLike | None = None) -> Path:
    """The parameter defaults file: ``explicit``, else ``copter.parm`` next to the binary."""
    p = Path(explicit) if explicit is not None else Path(binary).parent / "copter.parm"
    if not p.is_file():
        what = "--defaults" if explicit is not None else "defaults next to the binary"
        raise GfmavError(f"SITL parameter file {p} ({what}) not found; give --defaults FILE")
    return p.resolve()


ENV_PX4 = "GFMAV_PX4"
"""Environment variable naming PX4 SITL's ``run_instance.sh`` (``../shared/sitl/px4/``)."""

PX4_MAX_INSTANCE = 9
"""From instance 10 on every PX4 instance's API link goes to one port (``px4-rc.mavlink``)."""


def find_px4(explicit: str | os.PathLike | None = None) -> Path:
    """PX4 SITL's launcher ``run_instance.sh`` (with ``bin/px4`` and ``etc/`` beside it):
    ``explicit``, ``$GFMAV_PX4``, ``../shared/sitl/px4/run_instance.sh`` from the current
    folder or the repository.

    Raises
    ------
    GfmavError
        Not found, or not executable (one line).
    """
    def check(path: Path, origin: str) -> Path:
        if not path.is_file() or not os.access(path, os.X_OK):
            raise GfmavError(f"PX4 SITL launcher {path} ({origin}) not found or not executable")
        if not (path.parent / "bin" / "px4").is_file():
            raise GfmavError(f"PX4 SITL launcher {path} ({origin}) has no bin/px4 beside it")
        return path.resolve()

    if explicit is not None:
        return check(Path(explicit), "--px4")
    env = os.environ.get(ENV_PX4)
    if env:
        return check(Path(env), f"${ENV_PX4}")
    found, looked = _shared_sitl("px4/run_instance.sh", lambda p: p.is_file() and os.access(
        p, os.X_OK) and (p.parent / "bin" / "px4").is_file())
    if found is not None:
        return found
    raise GfmavError(f"no PX4 SITL found (looked for {', '.join(map(str, looked))}); give --px4 "
                     f"or set ${ENV_PX4}")


def px4_bin(launcher: Path, root: Path) -> Path:
    """A ``bin/`` PX4 can start from: its ``px4`` plus a ``px4-<module>`` command per module.

    PX4's start-up script runs each module as ``px4-<module>``, a symbolic link to ``px4``
    (``platforms/posix/src/px4/common/main.cpp``: a binary named ``px4-*`` is a client of
    the running server). A copy of the build that lost its links (each became a 3-byte file
    reading ``px4``) answers every one of them with "Permission denied" and boots nothing.
    So the links are made again in ``root/px4-bin`` (``px4`` itself a link to the real
    binary: PX4 finds its commands beside ``argv[0]``), and ``px4-alias.sh`` beside them."""
    src = launcher.parent / "bin"
    probe = src / "px4-param"
    if probe.is_symlink() or (probe.is_file() and os.access(probe, os.X_OK)):
        return src
    out = root / "px4-bin"
    out.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        target = out / f.name
        if target.is_symlink() or target.exists():
            continue
        if f.name == "px4" or f.name.endswith(".sh"):
            target.symlink_to(f.resolve())
        elif f.name.startswith("px4-"):
            target.symlink_to("px4")
    return out


def px4_ports(instance: int) -> list[tuple[str, int]]:
    """``(protocol, port)`` PX4 SITL instance ``I`` binds (``etc/init.d-posix/px4-rc.mavlink``):
    UDP 14580+I (API link), 18570+I (GCS link), 14280+I (payload), 13030+I (gimbal)."""
    return [("udp", 14580 + instance), ("udp", 18570 + instance), ("udp", 14280 + instance),
            ("udp", 13030 + instance)]


def px4_instance_taken(instance: int) -> bool:
    """Whether a PX4 server of instance ``I`` runs on this host: it holds an exclusive
    ``flock`` on ``/tmp/px4_lock-I`` while it runs (``platforms/posix/src/px4/common/main.cpp``,
    ``get_server_running``), whatever network namespace it is in."""
    import fcntl

    path = f"/tmp/px4_lock-{instance}"
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False
    except OSError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def instance_ports(instance: int) -> list[tuple[str, int]]:
    """``(protocol, port)`` an ArduPilot SITL instance binds besides its SERIAL0 target:
    UDP 5501+10 I (simulator input) and TCP 5760..5763+10 I (SERIAL0..2 and their spare)."""
    return [("udp", 5501 + 10 * instance)] + [("tcp", 5760 + 10 * instance + k) for k in range(4)]


def _port_free(proto: str, port: int, host: str = "0.0.0.0") -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM)
    try:
        if proto == "tcp":
            # SITL binds with SO_REUSEADDR: a connection in TIME_WAIT does not block it
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
    except OSError:
        return False
    finally:
        s.close()
    return True


def ports_in_use(ports: Iterable[tuple[str, int]]) -> list[tuple[str, int]]:
    """The ``(protocol, port)`` of ``ports`` that something on this machine already holds."""
    return [(proto, port) for proto, port in ports if not _port_free(proto, port)]
