"""Secure mode: a fleet certificate authority, per-node certificates, and the router's
default-deny access-control list generated from the key-space table.

Three pieces, each usable alone:

- **Certificates** (:func:`init_ca`, :func:`issue_cert`, :func:`list_certs`): one EC P-256 CA
  per fleet, and one EC P-256 key + certificate per node whose subject common name (CN) is the
  node's name (``r0``, ``offboard``, ``operator``, ``router``). The router's certificate also
  carries the host names and IP addresses robots dial, so clients can check it by name. Keys
  are unencrypted PKCS#8 PEM files with mode 0600 (Zenoh cannot read encrypted keys).
- **Access control** (:func:`build_acl`): Zenoh's ``access_control`` section with
  ``default_permission = "deny"`` and only *allow* rules. Each robot may publish only its own
  keys; only the offboard and operator identities may publish commands, goals, topology and
  operator orders; the world simulator (simulation only) may publish ``sim/...``. Who may
  publish what comes from :data:`protocols.keys.KEYS` (the ``publisher`` column), so the ACL
  cannot drift from the spec: a key whose publisher names no known role is an error.
- **Settings** (:func:`secure_settings`, :func:`secure_router_settings`): turn plain ``tcp/``
  settings into mutual-TLS ``tls/`` settings with one node's files.

Why default deny: Zenoh matches a rule only when the rule's key expression *includes* the
message's key expression. A deny rule on ``convoy/@v1/lab/r1/cmd`` does not include a put on
``convoy/@v1/lab/*/cmd`` or ``**``, so a default-allow list is bypassed by wildcards; with
default deny, a wildcard put that no allow rule includes is simply dropped.

Revocation: Zenoh has no certificate revocation list. A node is revoked by removing its name
from the ACL (``convoy certs acl`` without it) and restarting the router: its certificate still
completes the TLS handshake, but every message it sends or asks for is denied.

Size: The certificate authority and the access-control list it signs for stay together: the ACL
is written from the same node roles and key table the certificates name.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from convoy_runtime.engine.config import (
    RouterSettings,
    TlsSettings,
    ZenohSettings,
    dump_default_toml,
    to_toml,
)
from convoy_runtime.engine.errors import ConfigError
from protocols.errors import KeySpaceError
from protocols.keys import KEYS, ROOT, KeySpec, validate_id

CA_CERT_FILE = "ca.pem"
"""The fleet CA's certificate inside a certs directory (give it to every node)."""
CA_KEY_FILE = "ca.key"
"""The fleet CA's private key (keep it on the laptop that issues certificates, nowhere else)."""
ACL_FILE = "router-acl.json"
"""Default file name of the router's access-control JSON."""

CA_DAYS = 3650
"""Validity of a fleet CA (10 years)."""
NODE_DAYS = 825
"""Validity of a node certificate (about 27 months)."""
ROUTER_HOSTS = ("localhost", "127.0.0.1")
"""Names every router certificate carries, so loopback runs verify the router's name."""


class SecurityError(ConfigError):
    """A certificate, key or access-control input is missing, invalid or inconsistent."""


class CertRole(StrEnum):
    """What a certificate's holder is; decides its access-control rules."""

    ROBOT = "robot"
    OFFBOARD = "offboard"
    OPERATOR = "operator"
    ROUTER = "router"
    WORLD = "world"


# ------------------------------------------------------------------------------------------
# Certificates
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class NodeFiles:
    """The files a node needs for mutual TLS."""

    name: str
    ca_file: Path
    cert_file: Path
    key_file: Path


@dataclass(frozen=True, slots=True)
class CertInfo:
    """What :func:`list_certs` shows about one certificate."""

    name: str
    role: str
    fleet: str
    path: Path
    is_ca: bool
    not_after: dt.datetime
    hosts: tuple[str, ...]
    sha256: str
    signed_by_fleet_ca: bool


def _crypto() -> Any:
    # cryptography is needed only where certificates are made (the operator's laptop); robots
    # only read the PEM files through Zenoh, so the import waits until a certificate is built.
    try:
        from cryptography import x509
    except ImportError:  # pragma: no cover - depends on the installation
        raise SecurityError(
            "making certificates needs the 'cryptography' package: pip install cryptography"
        ) from None
    return x509


def _write_private(path: Path, data: bytes) -> None:
    # Create with 0600 from the start: a key must never be world-readable, even briefly.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _new_key() -> Any:
    from cryptography.hazmat.primitives.asymmetric import ec

    # P-256 ECDSA: accepted by rustls/webpki (Zenoh's TLS stack) and cheap on a Raspberry Pi.
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    ))


def _cert_pem(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(cert.public_bytes(serialization.Encoding.PEM))


def init_ca(certs_dir: Path, *, fleet: str, days: int = CA_DAYS, force: bool = False) -> Path:
    """Create the fleet CA (``ca.pem`` and ``ca.key``) in ``certs_dir``; return ``ca.pem``.

    Args:
        certs_dir: created if missing.
        fleet: the fleet id, written into the CA's name.
        days: validity in days.
        force: replace an existing CA (every certificate it issued stops being trusted).

    Raises:
        SecurityError: the CA exists and ``force`` is false, or ``fleet`` is not a valid id.
    """
    x509 = _crypto()
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    _valid_id(fleet, "fleet id")
    certs_dir.mkdir(parents=True, exist_ok=True)
    cert_path, key_path = certs_dir / CA_CERT_FILE, certs_dir / CA_KEY_FILE
    if (cert_path.exists() or key_path.exists()) and not force:
        raise SecurityError(f"a CA already exists in {certs_dir} (use --force to replace it; "
                            "every certificate it issued would stop being trusted)")
    key = _new_key()
    name = x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"convoy fleet {fleet}"),
        x509.NameAttribute(NameOID.COMMON_NAME, f"convoy {fleet} CA"),
    ])
    now = _now()
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=False, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
            encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_private(key_path, _key_pem(key))
    cert_path.write_bytes(_cert_pem(cert))
    return cert_path


def _load_ca(certs_dir: Path) -> tuple[Any, Any]:
    x509 = _crypto()
    from cryptography.hazmat.primitives import serialization

    cert_path, key_path = certs_dir / CA_CERT_FILE, certs_dir / CA_KEY_FILE
    if not cert_path.exists() or not key_path.exists():
        raise SecurityError(f"no fleet CA in {certs_dir}: run 'convoy certs init --dir "
                            f"{certs_dir} --fleet NAME' first")
    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise SecurityError(f"the CA in {certs_dir} cannot be read: {exc}") from None
    return cert, key


def _valid_id(value: str, what: str) -> str:
    try:
        return validate_id(value, what=what)
    except KeySpaceError as exc:
        raise SecurityError(str(exc)) from None


def _san_entries(x509: Any, hosts: Iterable[str]) -> list[Any]:
    out: list[Any] = []
    for host in dict.fromkeys(hosts):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            out.append(x509.DNSName(host))
    return out


def issue_cert(
    certs_dir: Path,
    name: str,
    *,
    role: CertRole,
    hosts: Sequence[str] = (),
    days: int = NODE_DAYS,
    force: bool = False,
) -> NodeFiles:
    """Create ``<name>.key`` and ``<name>.pem`` signed by the fleet CA in ``certs_dir``.

    The certificate's CN is ``name`` (what the router's ACL matches) and its organisational
    unit is ``role``. Its subject-alternative names are ``name`` and ``hosts``; a router's
    certificate always also carries ``localhost`` and ``127.0.0.1`` (:data:`ROUTER_HOSTS`).

    Args:
        certs_dir: the directory holding the fleet CA.
        name: the node's name; for a robot, its robot id.
        role: what the node is.
        hosts: more DNS names or IP addresses the node is reached at (routers).
        days: validity in days.
        force: replace an existing certificate of that name.

    Raises:
        SecurityError: no CA, a certificate of that name exists (and not ``force``), or the
            name is not a valid id (robots: not a reserved fleet-key name either).
    """
    x509 = _crypto()
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    role = CertRole(role)
    _valid_id(name, "robot id" if role is CertRole.ROBOT else "node name")
    ca_cert, ca_key = _load_ca(certs_dir)
    cert_path, key_path = certs_dir / f"{name}.pem", certs_dir / f"{name}.key"
    if name == CA_CERT_FILE.removesuffix(".pem"):
        raise SecurityError(f"{name!r} is the CA's file name; choose another node name")
    if (cert_path.exists() or key_path.exists()) and not force:
        raise SecurityError(f"a certificate for {name!r} already exists in {certs_dir} "
                            "(use --force to replace it)")
    all_hosts = [name, *hosts, *(ROUTER_HOSTS if role is CertRole.ROUTER else ())]
    key = _new_key()
    now = _now()
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([
            x509.NameAttribute(NameOID.ORGANIZATION_NAME,
                               ca_cert.subject.get_attributes_for_oid(
                                   NameOID.ORGANIZATION_NAME)[0].value),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role.value),
            x509.NameAttribute(NameOID.COMMON_NAME, name),
        ]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
            encipher_only=False, decipher_only=False), critical=True)
        # Every node is a TLS client of the router; routers are also servers. Both usages on
        # every certificate keep one file per node whatever its role.
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH,
                                              ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(_san_entries(x509, all_hosts)),
                       critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                       critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
                       critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_private(key_path, _key_pem(key))
    cert_path.write_bytes(_cert_pem(cert))
    return NodeFiles(name, certs_dir / CA_CERT_FILE, cert_path, key_path)


def node_files(certs_dir: Path, node: str) -> NodeFiles:
    """The CA, certificate and key files of ``node`` in ``certs_dir``.

    Raises:
        SecurityError: one of the three files is missing.
    """
    files = NodeFiles(node, certs_dir / CA_CERT_FILE, certs_dir / f"{node}.pem",
                      certs_dir / f"{node}.key")
    missing = [str(p) for p in (files.ca_file, files.cert_file, files.key_file) if not p.is_file()]
    if missing:
        raise SecurityError(f"TLS files of {node!r} missing: {', '.join(missing)} (make them "
                            f"with 'convoy certs issue {node} --dir {certs_dir}')")
    return files


def list_certs(certs_dir: Path) -> list[CertInfo]:
    """Every certificate (``*.pem``) in ``certs_dir``, the CA first, then by name.

    ``signed_by_fleet_ca`` tells whether the certificate's signature verifies with this
    directory's CA (a certificate copied in from another fleet shows ``False``).
    """
    x509 = _crypto()
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    ca_path = certs_dir / CA_CERT_FILE
    ca = x509.load_pem_x509_certificate(ca_path.read_bytes()) if ca_path.is_file() else None
    out: list[CertInfo] = []
    for path in sorted(certs_dir.glob("*.pem")):
        try:
            cert = x509.load_pem_x509_certificate(path.read_bytes())
        except ValueError:
            continue
        def attr(oid: Any, c: Any = cert) -> str:
            values = c.subject.get_attributes_for_oid(oid)
            return str(values[0].value) if values else ""
        try:
            basic = cert.extensions.get_extension_for_class(x509.BasicConstraints).value
            is_ca = bool(basic.ca)
        except x509.ExtensionNotFound:
            is_ca = False
        try:
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            hosts = tuple(str(v) for v in san.get_values_for_type(x509.DNSName)) + tuple(
                str(v) for v in san.get_values_for_type(x509.IPAddress))
        except x509.ExtensionNotFound:
            hosts = ()
        signed = False
        if ca is not None:
            try:
                cert.verify_directly_issued_by(ca)
                signed = True
            except (ValueError, TypeError, InvalidSignature):
                signed = False
        org = attr(NameOID.ORGANIZATION_NAME)
        out.append(CertInfo(
            name=attr(NameOID.COMMON_NAME),
            role="ca" if is_ca else attr(NameOID.ORGANIZATIONAL_UNIT_NAME),
            fleet=org.removeprefix("convoy fleet "),
            path=path,
            is_ca=is_ca,
            not_after=cert.not_valid_after_utc,
            hosts=hosts,
            sha256=cert.fingerprint(hashes.SHA256()).hex(),
            signed_by_fleet_ca=signed,
        ))
    out.sort(key=lambda c: (not c.is_ca, c.name))
    return out


def issue_fleet(
    certs_dir: Path,
    *,
    fleet: str,
    robots: Sequence[str],
    offboard: Sequence[str] = ("offboard",),
    operators: Sequence[str] = ("operator",),
    world: Sequence[str] = (),
    router_hosts: Sequence[str] = (),
) -> dict[str, NodeFiles]:
    """Make whatever is missing of a whole fleet's certificates; return every node's files.

    The CA is created if absent; a node whose certificate already exists keeps it. The router's
    certificate is named ``router``. Used by ``convoy demo --secure`` and the tests.
    """
    if not (certs_dir / CA_CERT_FILE).exists():
        init_ca(certs_dir, fleet=fleet)
    wanted: dict[str, CertRole] = {"router": CertRole.ROUTER}
    wanted.update({n: CertRole.ROBOT for n in robots})
    wanted.update({n: CertRole.OFFBOARD for n in offboard})
    wanted.update({n: CertRole.OPERATOR for n in operators})
    wanted.update({n: CertRole.WORLD for n in world})
    out: dict[str, NodeFiles] = {}
    for name, role in wanted.items():
        if (certs_dir / f"{name}.pem").exists() and (certs_dir / f"{name}.key").exists():
            out[name] = node_files(certs_dir, name)
        else:
            hosts = router_hosts if role is CertRole.ROUTER else ()
            out[name] = issue_cert(certs_dir, name, role=role, hosts=hosts)
    return out


# ------------------------------------------------------------------------------------------
# Access control
# ------------------------------------------------------------------------------------------

PUT = "put"
DECLARE_SUBSCRIBER = "declare_subscriber"
QUERY = "query"
REPLY = "reply"
DECLARE_QUERYABLE = "declare_queryable"
LIVELINESS_TOKEN = "liveliness_token"
DECLARE_LIVELINESS_SUBSCRIBER = "declare_liveliness_subscriber"
LIVELINESS_QUERY = "liveliness_query"
DECLARATIONS = (DECLARE_SUBSCRIBER, DECLARE_QUERYABLE, LIVELINESS_TOKEN,
                DECLARE_LIVELINESS_SUBSCRIBER)
"""Declarations the router forwards to a node so its publishers and queries find their peers."""

_PUBLISHER_WORDS: tuple[tuple[str, CertRole], ...] = (
    ("agent", CertRole.ROBOT),
    ("offboard", CertRole.OFFBOARD),
    ("operator", CertRole.OPERATOR),
    ("demo", CertRole.OPERATOR),
    ("world", CertRole.WORLD),
    ("tests", CertRole.OPERATOR),
    ("benchmark", CertRole.OPERATOR),
)
"""How the ``publisher`` column of the key table names roles. ``demo``, tests and benchmarks run
with the operator's identity: they are operator tools."""

ROBOT_READS = ("*/pose", "*/status", "*/history", "*/alive", "{self}/cmd", "{self}/correction",
               "topology", "operator", "plan", "offboard/alive")
"""What a robot may receive, relative to ``convoy/@v1/<fleet>/``: every robot's pose and status
(its predecessor's, and a leader checks the convoy), history (a late joiner) and presence, its
own commands and map corrections, the fleet topology, operator orders, the plan and the
offboard service's presence."""

WORLD_READS = ("sim/control",)
"""What the world simulator may receive: fault-injection orders."""


def publishers_of(spec: KeySpec) -> frozenset[CertRole]:
    """The roles allowed to publish ``spec``'s key, read from its ``publisher`` column.

    Raises:
        SecurityError: the column names no known role (extend :data:`_PUBLISHER_WORDS` when
            adding a kind of publisher, so that the ACL is decided on purpose).
    """
    # Whole words only: a substring test would read "agents" (or "management") as "agent"
    # and hand a robot a key it was never meant to publish.
    words = set(re.findall(r"[a-z]+", spec.publisher.lower()))
    roles = frozenset(role for word, role in _PUBLISHER_WORDS if word in words)
    if not roles:
        raise SecurityError(f"key {spec.subject!r}: publisher {spec.publisher!r} names no "
                            f"known role ({', '.join(w for w, _ in _PUBLISHER_WORDS)})")
    return roles


def _messages_for(spec: KeySpec) -> tuple[str, ...]:
    if spec.payload == "liveliness":
        return (LIVELINESS_TOKEN,)
    if spec.payload == "queryable":
        return (DECLARE_QUERYABLE, REPLY)
    return (PUT,)


def _spec_key(base: str, spec: KeySpec, robot: str) -> str:
    if spec.scope == "robot":
        return f"{base}/{robot}/{spec.subject}"
    return f"{base}/{spec.subject.replace('<robot>', '*')}"


@dataclass(frozen=True, slots=True)
class _Grant:
    messages: tuple[str, ...]
    flow: str
    key_exprs: tuple[str, ...]


def _publish_grants(base: str, role: CertRole, self_name: str, *, sim: bool) -> list[_Grant]:
    # A robot's grant names its own id; trusted roles write the per-robot keys they own for
    # every robot at once ("*"), which the rule includes also when they address one robot.
    robot_chunk = self_name if role is CertRole.ROBOT else "*"
    by_messages: dict[tuple[str, ...], list[str]] = {}
    for spec in KEYS:
        if spec.scope == "sim" and not sim:
            continue
        if role in publishers_of(spec):
            by_messages.setdefault(_messages_for(spec), []).append(
                _spec_key(base, spec, robot_chunk))
    return [_Grant(msgs, "ingress", tuple(sorted(keys))) for msgs, keys in
            sorted(by_messages.items())]


def _read_grants(base: str, reads: Sequence[str]) -> list[_Grant]:
    keys = tuple(f"{base}/{r}" for r in reads)
    return [
        _Grant((DECLARE_SUBSCRIBER, QUERY, DECLARE_LIVELINESS_SUBSCRIBER, LIVELINESS_QUERY),
               "ingress", keys),
        _Grant((PUT, REPLY, LIVELINESS_TOKEN), "egress", keys),
    ]


def _grants(fleet: str, name: str, role: CertRole, *, sim: bool) -> list[_Grant]:
    base = f"{ROOT}/{fleet}"
    grants = _publish_grants(base, role, name, sim=sim)
    if role is CertRole.ROBOT:
        grants += _read_grants(base, [r.format(self=name) for r in ROBOT_READS])
        # Queries for history reach the robot's queryable, also a query of every robot's
        # (``*/history``): zenoh checks the query's key expression, which a rule naming only
        # ``<self>/history`` does not include. The robot answers for its own history only (its
        # reply rule names its own key).
        grants.append(_Grant((QUERY,), "egress", (f"{base}/*/history",)))
    elif role is CertRole.WORLD:
        grants += _read_grants(base, WORLD_READS)
    else:
        # Offboard service and operator tools see the whole fleet; nothing outside it.
        grants += _read_grants(base, ("**",))
        grants.append(_Grant((QUERY,), "egress", (f"{base}/**",)))
    # Declarations carry no data; forwarding every declaration of the fleet lets a node's
    # publishers learn of the subscribers that want their samples (write-side filtering).
    grants.append(_Grant(DECLARATIONS, "egress", (f"{base}/**",)))
    return grants


def build_acl(
    fleet: str,
    robots: Sequence[str],
    *,
    offboard: Sequence[str] = ("offboard",),
    operators: Sequence[str] = ("operator",),
    world: Sequence[str] = (),
) -> dict[str, Any]:
    """The router's ``access_control`` section (default deny) for a fleet.

    Args:
        fleet: fleet id.
        robots: robot ids; each is also the CN of that robot's certificate.
        offboard: CNs of offboard-service certificates.
        operators: CNs of operator certificates (``convoy estop``, ``goal``, demo).
        world: CNs of world simulators (leave empty on a real fleet). The simulation-only
            keys (``sim/...``) get rules only when this is not empty.

    A name appears in exactly one list; a certificate whose CN is in none matches no subject
    and gets the default: deny everything.

    Raises:
        SecurityError: an invalid id, a duplicate name, or no robot.
    """
    _valid_id(fleet, "fleet id")
    if not robots:
        raise SecurityError("an access-control list needs at least one robot")
    identities: dict[str, CertRole] = {}
    for names, role in ((robots, CertRole.ROBOT), (offboard, CertRole.OFFBOARD),
                        (operators, CertRole.OPERATOR), (world, CertRole.WORLD)):
        for name in names:
            _valid_id(name, "robot id" if role is CertRole.ROBOT else "node name")
            if name in identities:
                raise SecurityError(f"{name!r} is listed twice (as {identities[name].value} and "
                                    f"{role.value}); one certificate name, one role")
            identities[name] = role
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name, role in identities.items():
        rule_ids = []
        for i, grant in enumerate(_grants(fleet, name, role, sim=bool(world))):
            rule_id = f"{role.value}:{name}:{i}"
            rule_ids.append(rule_id)
            rules.append({
                "id": rule_id,
                "permission": "allow",
                "flows": [grant.flow],
                "messages": list(grant.messages),
                "key_exprs": list(grant.key_exprs),
            })
        subject_id = f"{role.value}:{name}"
        subjects.append({"id": subject_id, "cert_common_names": [name]})
        policies.append({"id": subject_id, "rules": rule_ids, "subjects": [subject_id]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _acl_allows(acl: Mapping[str, Any], name: str, flow: str, message: str, key: str) -> bool:
    """Whether ``acl`` lets ``name`` send (ingress) or receive (egress) ``message`` on ``key``:
    some allow rule of its policy includes ``key`` (zenoh's own inclusion test)."""
    import zenoh

    target = zenoh.KeyExpr(key)
    policy = next((p for p in acl["policies"] if p["id"].endswith(f":{name}")), None)
    if policy is None:
        return False
    return any(
        rule["permission"] == "allow" and flow in rule["flows"] and message in rule["messages"]
        and any(zenoh.KeyExpr(k).includes(target) for k in rule["key_exprs"])
        for rule in acl["rules"] if rule["id"] in policy["rules"])


def access_table(fleet: str = "lab") -> list[tuple[str, str, str, str]]:
    """Who may put, subscribe to and query every key, read back from :func:`build_acl`.

    One row per key of :data:`protocols.keys.KEYS` (relative to ``convoy/@v1/<fleet>/``):
    ``(key, put, subscribe, query)``, each cell the identities allowed, ``nobody`` if none.
    "Put" is what the key carries: a sample, a liveliness token, or (a queryable) receiving
    queries and replying. Built from an ACL with two robots, the offboard service, the operator
    and a world simulator; ``docs/security.md`` holds this table (a test compares them).
    """
    acl = build_acl(fleet, ["r0", "r1"], world=["world"])
    base = f"{ROOT}/{fleet}"
    rows = []
    for spec in KEYS:
        per_robot = spec.scope == "robot" or "<robot>" in spec.subject
        if spec.scope == "robot":
            label, key = f"<robot>/{spec.subject}", f"{base}/r0/{spec.subject}"
        else:
            label, key = spec.subject, f"{base}/{spec.subject.replace('<robot>', 'r0')}"
        put: tuple[tuple[str, str], ...]
        if spec.payload == "liveliness":
            put = ((LIVELINESS_TOKEN, "ingress"),)
            sub = ((DECLARE_LIVELINESS_SUBSCRIBER, "ingress"), (LIVELINESS_TOKEN, "egress"))
            query = ((LIVELINESS_QUERY, "ingress"), (LIVELINESS_TOKEN, "egress"))
        elif spec.payload == "queryable":
            put = ((DECLARE_QUERYABLE, "ingress"), (QUERY, "egress"), (REPLY, "ingress"))
            sub = ((DECLARE_SUBSCRIBER, "ingress"), (PUT, "egress"))
            query = ((QUERY, "ingress"), (REPLY, "egress"))
        else:
            put = ((PUT, "ingress"),)
            sub = ((DECLARE_SUBSCRIBER, "ingress"), (PUT, "egress"))
            query = ((QUERY, "ingress"), (REPLY, "egress"))
        who = (("r0", "the robot" if per_robot else "robots"),
               ("r1", "other robots" if per_robot else ""),
               ("offboard", "offboard"), ("operator", "operator"), ("world", "world"))

        def cell(needs: tuple[tuple[str, str], ...], key: str = key,
                 who: tuple[tuple[str, str], ...] = who) -> str:
            names = [label for name, label in who if label and all(
                _acl_allows(acl, name, flow, message, key) for message, flow in needs)]
            return ", ".join(names) or "nobody"

        rows.append((label, cell(put), cell(sub), cell(query)))
    return rows


def write_acl(path: Path, acl: Mapping[str, Any]) -> Path:
    """Write ``acl`` as JSON (what ``[zenoh] access_control_file`` points at); return ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(acl, indent=2) + "\n", encoding="utf-8")
    return path


# ------------------------------------------------------------------------------------------
# Settings
# ------------------------------------------------------------------------------------------


def _tls_endpoint(endpoint: str) -> str:
    proto, _, rest = endpoint.partition("/")
    if proto in ("tcp", "tls"):
        return f"tls/{rest}"
    raise SecurityError(f"endpoint {endpoint!r}: secure mode runs over TLS; use tcp/ or tls/")


def secure_settings(certs_dir: Path, node: str, base: ZenohSettings) -> ZenohSettings:
    """``base`` with mutual TLS on: ``node``'s certificate and key, the fleet CA, ``tls/``
    endpoints instead of ``tcp/``, and the router's name checked against its certificate.

    Raises:
        SecurityError: a TLS file of ``node`` is missing, or an endpoint is not tcp/ or tls/.
    """
    files = node_files(certs_dir, node)
    tls = TlsSettings(
        enabled=True,
        ca_file=files.ca_file.resolve(),
        cert_file=files.cert_file.resolve(),
        key_file=files.key_file.resolve(),
        # The client trusts the public Web PKI roots besides the fleet CA, so without the name
        # check any publicly issued certificate could stand in for the router.
        verify_name_on_connect=True,
    )
    return base.model_copy(update={
        "tls": tls,
        "connect": [_tls_endpoint(e) for e in base.connect],
        "listen": [_tls_endpoint(e) for e in base.listen],
    })


def secure_router_settings(
    certs_dir: Path,
    fleet: str,
    robots: Sequence[str],
    listen: Sequence[str],
    *,
    offboard: Sequence[str] = ("offboard",),
    operators: Sequence[str] = ("operator",),
    world: Sequence[str] = (),
    acl_file: Path | None = None,
) -> RouterSettings:
    """Router settings in secure mode: mutual TLS with the ``router`` certificate on ``listen``
    (``tcp/`` becomes ``tls/``) and the fleet's default-deny ACL written to ``acl_file``
    (default ``<certs_dir>/router-acl.json``).

    Raises:
        SecurityError: the router's TLS files are missing, or the ACL inputs are invalid.
    """
    acl_path = write_acl(acl_file or certs_dir / ACL_FILE, build_acl(
        fleet, robots, offboard=offboard, operators=operators, world=world))
    base = ZenohSettings.model_validate({"mode": "router", "connect": [], "listen": list(listen)})
    zenoh = secure_settings(certs_dir, "router", base).model_copy(
        update={"access_control_file": acl_path.resolve()})
    return RouterSettings.model_validate({"fleet": fleet, "zenoh": zenoh.model_dump()})


def write_router_config(settings: RouterSettings, path: Path) -> Path:
    """Write ``settings`` as a router TOML file (``convoy router --config PATH``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = dump_default_toml(RouterSettings, header="convoy router (secure mode)",
                             overrides=settings.model_dump(mode="json"))
    path.write_text(text, encoding="utf-8")
    return path


def secure_config_file(path: Path, certs_dir: Path, node: str) -> Path:
    """Rewrite the ``[zenoh]`` section of the TOML config ``path`` (an agent's, the world's, the
    offboard service's) for secure mode with ``node``'s certificate; return ``path``.

    Raises:
        ConfigError: the file is not TOML or its ``[zenoh]`` section is invalid.
        SecurityError: ``node``'s TLS files are missing.
    """
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"config file {path} cannot be read as TOML: {exc}") from None
    try:
        base = ZenohSettings.model_validate(data.get("zenoh", {}))
    except ValidationError as exc:
        raise ConfigError(f"config file {path}: invalid [zenoh] section: {exc}") from None
    data["zenoh"] = zenoh_table(secure_settings(certs_dir, node, base))
    path.write_text(to_toml(data), encoding="utf-8")
    return path


def zenoh_table(settings: ZenohSettings) -> dict[str, Any]:
    """The ``[zenoh]`` section of ``settings`` as TOML-ready values (paths as strings), for
    writers of config files such as ``convoy demo``."""
    out: dict[str, Any] = settings.model_dump(mode="json", exclude_defaults=True)
    if settings.tls.enabled:
        out["tls"] = settings.tls.model_dump(mode="json")
    return out
