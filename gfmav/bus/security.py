"""Mission keys: who may join a mission's Zenoh bus, and what each member may say on it.

``gfmav keys MISSION --out DIR`` writes a small public-key infrastructure for one mission:

================================  =========================================================
file                              what it is
================================  =========================================================
``ca.crt``, ``ca.key``            the mission's certificate authority (self-signed); the key
                                  only issues certificates, no process of a run reads it
``<agent id>.crt``, ``.key``      one identity per agent, common name = the agent id
``_supervisor.crt``, ``.key``     the router of ``gfmav run``/``gfmav demo``
``_monitor.crt``, ``.key``        a read-only observer (``gfmav monitor``)
``monitor.json5``                 a Zenoh configuration for the monitor identity
``mission.json``                  the mission name, its identities and the validity
================================  =========================================================

The two service names start with ``_``, which an agent id cannot
(:func:`gfmav.bus.keys.check_name`), so no agent can be issued a service's common name.
Keys are ECDSA P-256 (PKCS#8 PEM, mode 0600); certificates carry subjectAltName
``127.0.0.1``/``::1``/``localhost`` so Zenoh's name verification holds on loopback. (Zenoh's
rustls also opened a session with Ed25519 certificates, tried on 1.10.2; P-256 is kept as
the curve every TLS stack a vehicle computer may run, mbedTLS in zenoh-pico included, has.)

With ``--zenoh-tls DIR`` the run's supervisor is a Zenoh *router* listening on
``tls/127.0.0.1:PORT`` with mutual TLS, and every agent a *client* of it that presents its
own certificate: a peer without a certificate of the mission's CA cannot open a session, and
since every message passes the router, the router's ``access_control`` (subjects by
certificate common name, default deny) decides who may put on which key:
:func:`access_control` gives agent ``X`` ``put`` on ``gfmav/<mission>/X/{state,telemetry,
ready}`` and a liveliness token on ``gfmav/<mission>/X/presence`` only, and the monitor no
``put`` at all.

Sources followed (Zenoh 1.x, checked against the installed eclipse-zenoh 1.10.2, whose
configuration parser knows every key used here):

- TLS: https://zenoh.io/docs/manual/tls and ``DEFAULT_CONFIG.json5`` of eclipse-zenoh/zenoh,
  ``transport/link/tls``: ``root_ca_certificate``, ``listen_certificate``,
  ``listen_private_key``, ``enable_mtls``, ``connect_certificate``, ``connect_private_key``,
  ``verify_name_on_connect``, ``close_link_on_expiration``.
- Access control: https://zenoh.io/docs/manual/access-control (the 1.0 ``access_control``
  with ``rules`` / ``subjects`` / ``policies``, subjects by ``cert_common_names``,
  ``default_permission``, message types ``put``, ``delete``, ``declare_subscriber``,
  ``query``, ``reply``, ``declare_queryable``, ``liveliness_token``,
  ``declare_liveliness_subscriber``, ``liveliness_query``; explicit deny > explicit allow >
  default). Its note that a rule's key expression must *include* the message's key (no
  partial overlap) is why subscriptions are allowed on ``gfmav/<mission>/**``.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path

from gfmav.argtypes import positive
from gfmav.bus import keys as _keys
from gfmav.errors import GfmavError

__all__ = ["MissionKeyError", "SUPERVISOR", "MONITOR", "DEFAULT_DAYS", "Identity", "MissionKeys",
           "write_mission_keys", "load_keys", "access_control", "tls_settings",
           "keys_beside", "add_subcommands"]

SUPERVISOR = "_supervisor"
"""Common name of the run's router (cannot be an agent id)."""

MONITOR = "_monitor"
"""Common name of the read-only observer (cannot be an agent id)."""

DEFAULT_DAYS = 30.0
"""Validity of the certificates ``gfmav keys`` writes unless told otherwise, in days."""

MANIFEST = "mission.json"
CA = "ca"
_LOOPBACK_NAMES = ("localhost",)
_LOOPBACK_IPS = ("127.0.0.1", "::1")


class MissionKeyError(GfmavError, ValueError):
    """A mission key folder, certificate or private key is missing or unusable (names the file)."""


@dataclass(frozen=True)
class Identity:
    """One checked certificate and private key of a mission key folder."""

    name: str
    """Common name: an agent id, :data:`SUPERVISOR` or :data:`MONITOR`."""
    cert: Path
    """PEM certificate signed by the mission CA."""
    key: Path
    """PEM private key matching :attr:`cert` (mode 0600)."""
    ca: Path
    """The mission CA certificate every peer is checked against."""
    not_after: _dt.datetime
    """End of the certificate's validity (UTC)."""


@dataclass(frozen=True)
class MissionKeys:
    """A key folder written by ``gfmav keys``: where it is and what it was made for."""

    folder: Path
    mission: str
    """Name of the mission the keys were written for."""
    agents: tuple[str, ...]
    """Agent ids with an identity in the folder."""

    def identity(self, name: str) -> Identity:
        """The checked identity `name` (see :func:`_check_identity`, whose errors it raises)."""
        if name not in (*self.agents, SUPERVISOR, MONITOR):
            raise MissionKeyError(f"{self.folder / MANIFEST}: no identity {name!r} for mission "
                            f"{self.mission} (agents: {', '.join(self.agents)})")
        return _check_identity(self.folder, name)


# ---- writing


def write_mission_keys(mission: str, agents, out: Path, *, days: float = DEFAULT_DAYS,
                       force: bool = False, now: _dt.datetime | None = None) -> list[Path]:
    """Write a mission CA and one identity per agent, the supervisor and the monitor.

    Parameters
    ----------
    mission : str
        Mission name (recorded in ``mission.json``).
    agents : iterable of str
        Agent ids: each gets a certificate whose common name is the id.
    out : Path
        Folder to write into (created, mode 0700).
    days : float
        Validity of every certificate, from now (minus five minutes for clock skew).
    force : bool
        Replace files that exist; without it an existing file is an error and nothing is
        written.
    now : datetime, optional
        Start of the validity (default: the current time; tests pass another).

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    MissionKeyError
        Naming the file that exists (without `force`) or cannot be written.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    agents = [_keys.check_name(a) for a in agents]
    _keys.check_name(mission, "mission")
    if not days > 0:
        raise MissionKeyError(f"certificate validity must be > 0 days, got {days!r}")
    out = Path(out)
    names = [CA, *agents, SUPERVISOR, MONITOR]
    files = [out / f"{n}{ext}" for n in names for ext in (".crt", ".key")]
    files += [out / MANIFEST, out / "monitor.json5"]
    if not force:
        for f in files:
            if f.exists():
                raise MissionKeyError(f"{f}: exists (use --force to replace the mission's keys)")
    try:
        out.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as e:
        raise MissionKeyError(f"{out}: cannot create the key folder ({e.strerror})") from None
    now = now or _dt.datetime.now(_dt.UTC)
    start, end = now - _dt.timedelta(minutes=5), now + _dt.timedelta(days=days)

    def name(cn: str):
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"gfmav mission {mission}"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name(f"gfmav {mission} CA")
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256()))
    pem_key = lambda k: k.private_bytes(serialization.Encoding.PEM,  # noqa: E731
                                        serialization.PrivateFormat.PKCS8,
                                        serialization.NoEncryption())
    written = []
    written += _write(out / f"{CA}.crt", ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    written += _write(out / f"{CA}.key", pem_key(ca_key), 0o600)
    san = x509.SubjectAlternativeName(
        [x509.DNSName(n) for n in _LOOPBACK_NAMES]
        + [x509.IPAddress(ipaddress.ip_address(ip)) for ip in _LOOPBACK_IPS])
    for cn in [*agents, SUPERVISOR, MONITOR]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder().subject_name(name(cn)).issuer_name(ca_name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False, crl_sign=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            # every identity is a TLS client of the router; the router is also its server
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH,
                                                  ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .add_extension(san, critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
        written += _write(out / f"{cn}.crt", cert.public_bytes(serialization.Encoding.PEM), 0o644)
        written += _write(out / f"{cn}.key", pem_key(key), 0o600)
    manifest = {"mission": mission, "agents": agents, "supervisor": SUPERVISOR,
                "monitor": MONITOR, "not_after": end.isoformat(timespec="seconds"),
                "key_type": "ECDSA P-256"}
    written += _write(out / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode(), 0o644)
    written += _write(out / "monitor.json5",
                      (json.dumps(_monitor_config(out), indent=2) + "\n").encode(), 0o644)
    return written


def _monitor_config(out: Path) -> dict:
    """A Zenoh configuration for ``gfmav monitor --zenoh-config`` as the monitor identity."""
    tls = {k.split("/")[-1]: v for k, v in
           tls_settings(Identity(MONITOR, (out / f"{MONITOR}.crt").resolve(),
                                 (out / f"{MONITOR}.key").resolve(),
                                 (out / f"{CA}.crt").resolve(), _dt.datetime.now(_dt.UTC)),
                        listen=False).items()}
    return {"mode": "client", "transport": {"link": {"tls": tls}}}


def _write(path: Path, data: bytes, mode: int) -> list[Path]:
    try:
        if path.exists():
            path.unlink()  # only reached with --force; a fresh file gets the mode below
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(path, mode)  # whatever the umask
    except OSError as e:
        raise MissionKeyError(f"{path}: cannot write ({e.strerror})") from None
    return [path]


# ---- reading and checking


def load_keys(folder: str | Path, mission: str | None = None) -> MissionKeys:
    """Read a key folder's ``mission.json`` and check it is for `mission`.

    Raises
    ------
    MissionKeyError
        The folder or its manifest is missing or malformed, or the keys are for another
        mission (names the file).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MissionKeyError(f"{folder}: no such key folder (gfmav keys MISSION --out {folder} "
                        "writes one)")
    path = folder / MANIFEST
    try:
        manifest = json.loads(path.read_text())
        name = _keys.check_name(manifest["mission"], "mission")
        agents = tuple(_keys.check_name(a) for a in manifest["agents"])
    except FileNotFoundError:
        raise MissionKeyError(f"{path}: missing (not a folder written by gfmav keys)") from None
    except (OSError, ValueError, KeyError, TypeError, GfmavError) as e:
        raise MissionKeyError(f"{path}: not a gfmav keys manifest ({e})") from None
    if mission is not None and name != mission:
        raise MissionKeyError(f"{path}: keys are for mission {name!r}, not {mission!r}")
    return MissionKeys(folder=folder, mission=name, agents=agents)


def _check_identity(folder: Path, name: str) -> Identity:
    """Load ``<name>.crt``/``.key`` and check them against ``ca.crt``: common name `name`,
    signed by the CA, valid now, the key matching the certificate and not readable by others."""
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    ca_path, cert_path, key_path = (folder / f"{CA}.crt", folder / f"{name}.crt",
                                    folder / f"{name}.key")
    ca = _read_cert(ca_path)
    cert = _read_cert(cert_path)
    now = _dt.datetime.now(_dt.UTC)
    for path, c in ((ca_path, ca), (cert_path, cert)):
        if now > c.not_valid_after_utc:
            raise MissionKeyError(f"{path}: certificate expired on "
                            f"{c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC (gfmav keys --force "
                            "writes new ones)")
        if now < c.not_valid_before_utc:
            raise MissionKeyError(f"{path}: certificate not valid before "
                            f"{c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC (check the clock)")
    cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [name]:
        raise MissionKeyError(f"{cert_path}: certificate is for {', '.join(map(str, cns)) or 'nobody'}, "
                        f"not {name!r}")
    try:
        cert.verify_directly_issued_by(ca)
    except (InvalidSignature, ValueError, TypeError) as e:  # InvalidSignature has no message
        raise MissionKeyError(f"{cert_path}: not signed by the mission CA {ca_path} "
                        f"({type(e).__name__})") from None
    try:
        mode = stat.S_IMODE(key_path.stat().st_mode)
        data = key_path.read_bytes()
    except FileNotFoundError:
        raise MissionKeyError(f"{key_path}: missing private key") from None
    except OSError as e:
        raise MissionKeyError(f"{key_path}: cannot read ({e.strerror})") from None
    if mode & 0o077:
        raise MissionKeyError(f"{key_path}: private key readable by others (mode {mode:04o}; "
                        f"chmod 600 {key_path})")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as e:
        raise MissionKeyError(f"{key_path}: not an unencrypted PEM private key ({e})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey) or \
            key.public_key().public_numbers() != getattr(cert.public_key(), "public_numbers",
                                                          lambda: None)():
        raise MissionKeyError(f"{key_path}: private key does not match {cert_path}")
    return Identity(name=name, cert=cert_path.resolve(), key=key_path.resolve(),
                    ca=ca_path.resolve(), not_after=cert.not_valid_after_utc)


def _read_cert(path: Path):
    from cryptography import x509

    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissionKeyError(f"{path}: missing certificate") from None
    except OSError as e:
        raise MissionKeyError(f"{path}: cannot read ({e.strerror})") from None
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError:
        raise MissionKeyError(f"{path}: not a PEM certificate") from None


# ---- Zenoh configuration


def tls_settings(identity: Identity, *, listen: bool) -> dict[str, object]:
    """``transport/link/tls/*`` settings for `identity` (paths to :func:`zenoh.Config.insert_json5`).

    Parameters
    ----------
    identity : Identity
        Who this session is.
    listen : bool
        True for the router: its certificate is also the server certificate and it requires
        every client to present one of the mission CA (``enable_mtls``).

    Returns
    -------
    dict
        Zenoh configuration path -> value.
    """
    root = "transport/link/tls/"
    out: dict[str, object] = {
        root + "root_ca_certificate": str(identity.ca),
        root + "connect_certificate": str(identity.cert),
        root + "connect_private_key": str(identity.key),
        root + "enable_mtls": True,
        root + "verify_name_on_connect": True,
        # a certificate that expires during a run closes its link instead of living on
        root + "close_link_on_expiration": True,
    }
    if listen:
        out[root + "listen_certificate"] = str(identity.cert)
        out[root + "listen_private_key"] = str(identity.key)
    return out


_PUT_MESSAGES = ["put", "delete"]
_READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_EVERY_MESSAGE = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                  "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def access_control(mission: str, agents) -> dict:
    """The router's ``access_control`` for a mission: default deny, subjects by common name.

    On what the router receives (``ingress``): agent ``X`` may put (and delete) on its own
    ``state``, ``telemetry`` and ``ready`` keys and hold a liveliness token on its own
    ``presence`` key; every member (agents and :data:`MONITOR`) may subscribe to the
    mission's keys and to presence; the monitor may do nothing else. On what the router sends
    (``egress``) every member receives the mission's traffic: it reached the router through
    an ingress rule. Anything else, e.g. an agent's put on another agent's key or on another
    mission's, matches no allow rule and is dropped by the router.

    Parameters
    ----------
    mission : str
        Mission name (the key prefix ``gfmav/<mission>``).
    agents : iterable of str
        The agent ids, the common names of their certificates.

    Returns
    -------
    dict
        The value of Zenoh's ``access_control`` configuration.
    """
    agents = [_keys.check_name(a) for a in agents]
    everything = f"{_keys.PREFIX}/{_keys.check_name(mission, 'mission')}/**"
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": _READ_MESSAGES,
         "key_exprs": [everything]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": _EVERY_MESSAGE,
         "key_exprs": [everything]},
    ]
    subjects = [{"id": f"cn:{n}", "cert_common_names": [n]} for n in [*agents, MONITOR]]
    policies = [{"id": "members", "rules": ["read", "deliver"],
                 "subjects": [s["id"] for s in subjects]}]
    for a in agents:
        rules += [
            {"id": f"own:{a}", "permission": "allow", "flows": ["ingress"],
             "messages": _PUT_MESSAGES,
             "key_exprs": [_keys.state_key(mission, a), _keys.telemetry_key(mission, a),
                           _keys.ready_key(mission, a)]},
            {"id": f"presence:{a}", "permission": "allow", "flows": ["ingress"],
             "messages": ["liveliness_token"], "key_exprs": [_keys.presence_key(mission, a)]},
        ]
        policies.append({"id": f"own:{a}", "rules": [f"own:{a}", f"presence:{a}"],
                         "subjects": [f"cn:{a}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def keys_beside(mission_arg: str | None, mission: str) -> Path:
    """Where ``gfmav keys`` writes a mission's key folder by default and where ``gfmav run``
    looks for it: beside the mission file (``mission/sitl_quad.toml`` →
    ``mission/sitl_quad.keys``), or ``./<name>.keys`` for the embedded default mission."""
    if mission_arg:
        return Path(mission_arg).with_suffix(".keys")
    return Path.cwd() / f"{mission}.keys"


# ---- gfmav keys


def cmd_keys(args) -> int:
    from gfmav.mission import load_mission

    m = load_mission(args.mission)
    if args.out is None:
        args.out = str(keys_beside(args.mission, m.name))
    written = write_mission_keys(m.name, [a.id for a in m.agents], Path(args.out),
                                 days=args.days, force=args.force)
    keys = load_keys(args.out, m.name)
    for n in (*keys.agents, SUPERVISOR, MONITOR):
        keys.identity(n)  # what was written reads back
    print(f"mission {m.name}: CA and {len(m.agents)} agent identities + {SUPERVISOR} + "
          f"{MONITOR} in {args.out}/ ({len(written)} files, ECDSA P-256, valid "
          f"{args.days:g} days); keep ca.key offline, give each agent only its own .key")
    return 0


def add_subcommands(sub) -> None:
    s = sub.add_parser("keys", help="write a mission CA and one TLS identity per agent, the "
                                    "supervisor and a read-only monitor (for --zenoh-tls)")
    s.add_argument("mission", nargs="?", help="mission file (default: the embedded default)")
    s.add_argument("--out", metavar="DIR",
                   help="key folder to write (default: beside the mission file, MISSION.keys, "
                        "where gfmav run finds it; ./NAME.keys for the embedded default)")
    s.add_argument("--days", type=positive("days"), default=DEFAULT_DAYS, metavar="D",
                   help=f"validity of the certificates (default {DEFAULT_DAYS:g} days)")
    s.add_argument("--force", action="store_true", help="replace an existing key folder's files")
    s.set_defaults(func=cmd_keys)
