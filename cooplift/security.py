"""A locked-down network, one flag away (`--secure DIR`): Zenoh over TLS with mutual authentication, and access
rules on the simhost's router that give every role only the keys its job needs.

`cooplift certs DIR` makes the material: a CA and, per role, a certificate whose common name is the role's identity
("sim", "planner", "view", "user", "agent-<id>", "bridge-<id>", "vehicle-<id>"); ECDSA P-256 keys in PKCS#8, mode
0600. The rules are built from the identities present in DIR and the run id (zenoh 1.10's access control: default
deny, flows seen from the router: ingress = from that client, egress = to it; the router's own session, the
simhost's, is not subject to them).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from pathlib import Path

from cooplift.wire import Keys

CA = "ca"
FIXED_ROLES = ("sim", "planner", "view", "user")


class SecurityError(RuntimeError):
    """Missing or unusable security material; str() says which file."""


def material(folder: str | Path, identity: str) -> dict[str, str]:
    """The CA, certificate and key paths of an identity, checked to exist and to belong together (verify)."""
    d = Path(folder)
    files = {"ca": d / f"{CA}.pem", "cert": d / f"{identity}.pem", "key": d / f"{identity}.key"}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise SecurityError(f"--secure {folder}: no {', '.join(missing)} (make them with `cooplift certs {folder}`)")
    verify(folder, [identity])
    return {k: str(p) for k, p in files.items()}


def verify(folder: str | Path, names: list[str] | None = None) -> None:
    """Every certificate of names (default: all in the folder) is signed by the folder's CA and matches its key; a
    SecurityError names the first one that is not (TLS would refuse it later, with a timeout and no reason)."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization

    d = Path(folder)
    try:
        ca = x509.load_pem_x509_certificate((d / f"{CA}.pem").read_bytes())
    except (OSError, ValueError) as exc:
        raise SecurityError(f"--secure {folder}: {CA}.pem is not a certificate ({exc})") from None
    for name in identities(d) if names is None else names:
        cert_path, key_path = d / f"{name}.pem", d / f"{name}.key"
        try:
            cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
            key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as exc:
            raise SecurityError(f"--secure {folder}: {name}'s certificate or key is unreadable ({exc})") from None
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature):
            raise SecurityError(f"--secure {folder}: {cert_path.name} was not signed by its {CA}.pem (left from an "
                                f"earlier `cooplift certs`?): make the folder again with `cooplift certs {folder} "
                                f"--force`") from None
        if cert.public_key() != key.public_key():
            raise SecurityError(f"--secure {folder}: {key_path.name} is not the key of {cert_path.name}")


def identities(folder: str | Path) -> list[str]:
    """Every identity with a certificate in the folder."""
    return sorted(p.stem for p in Path(folder).glob("*.pem") if p.stem != CA)


def make_certs(folder: str | Path, drones: list[str], hosts: list[str] = (), force: bool = False) -> list[Path]:
    """A CA (its key kept, 0600, for add_drones) and a certificate per role (each drone its agent, bridge and
    vehicle) into folder; hosts: the names or addresses the simhost is reached at besides localhost/127.0.0.1 (they
    go into its certificate). A folder that holds certificates is refused (one CA per folder) unless force, which
    removes them first."""
    from cryptography.hazmat.primitives import serialization

    d = Path(folder)
    held = held_files(d)
    if held and not force:
        raise SecurityError(f"{d} already holds certificates ({', '.join(p.name for p in held[:3])}"
                            f"{', ...' if len(held) > 3 else ''}): --drone ID adds one, --force makes all new")
    for p in held:
        p.unlink()
    d.mkdir(parents=True, exist_ok=True)
    ca_key, ca_cert = _ca()
    written = [_write(d / f"{CA}.pem", ca_cert.public_bytes(serialization.Encoding.PEM)),
               _write(d / f"{CA}.key", _key_bytes(ca_key), 0o600)]
    names = [*FIXED_ROLES, *_drone_roles(drones)]
    for cn in names:
        written += _write_leaf(d, ca_key, ca_cert, cn, hosts if cn == "sim" else ())
    return written


def add_drones(folder: str | Path, drones: list[str]) -> tuple[list[Path], list[str]]:
    """Certificates for the drones of the list that have none yet, signed by the folder's kept CA key: (files written,
    the drones left as they were)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    d = Path(folder)
    try:
        ca_cert = x509.load_pem_x509_certificate((d / f"{CA}.pem").read_bytes())
        ca_key = serialization.load_pem_private_key((d / f"{CA}.key").read_bytes(), password=None)
    except (OSError, ValueError, TypeError):
        raise SecurityError(f"{d}: no usable {CA}.pem and {CA}.key to sign with (a folder made before the CA key was "
                            f"kept): make all new with --force") from None
    have = set(identities(d))
    kept = [i for i in drones if f"agent-{i}" in have]
    written: list[Path] = []
    for cn in _drone_roles([i for i in drones if i not in kept]):
        written += _write_leaf(d, ca_key, ca_cert, cn, ())
    return written, kept


def held_files(folder: Path) -> list[Path]:
    """The certificates and keys in a folder (what `cooplift certs` writes)."""
    return sorted(p for p in folder.glob("*") if p.suffix in (".pem", ".key") and p.is_file()) \
        if folder.is_dir() else []


def _drone_roles(drones: list[str]) -> list[str]:
    return [f"{role}-{i}" for i in drones for role in ("agent", "bridge", "vehicle")]


def _write_leaf(d: Path, ca_key, ca_cert, cn: str, hosts) -> list[Path]:
    from cryptography.hazmat.primitives import serialization

    key, cert = _leaf(ca_key, ca_cert, cn, hosts)
    return [_write(d / f"{cn}.pem", cert.public_bytes(serialization.Encoding.PEM)),
            _write(d / f"{cn}.key", _key_bytes(key), 0o600)]


def _key_bytes(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _write(path: Path, data: bytes, mode: int = 0o644) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)
    return path


def _ca():
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "cooplift-ca")])
    now = dt.datetime.now(dt.UTC)
    usage = x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                          key_encipherment=False, data_encipherment=False, key_agreement=False, encipher_only=False,
                          decipher_only=False)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=3650))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(usage, critical=True).sign(key, hashes.SHA256()))
    return key, cert


def _leaf(ca_key, ca_cert, cn: str, hosts):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    alt: list = [x509.DNSName("localhost"), x509.DNSName(cn), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for h in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=825))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


# --- the access rules -------------------------------------------------------------------------------------------
def _rules_of(cn: str, k: Keys) -> list[tuple[str, str, list[str]]]:
    """(flow, messages, keys) that identity cn may use in run k; every client also gets _common."""
    sub = lambda *keys: [("ingress", "declare_subscriber", list(keys)), ("egress", "put delete", list(keys))]  # noqa: E731
    put = lambda *keys: [("ingress", "put delete", list(keys))]  # noqa: E731
    token = lambda *keys: [("ingress", "liveliness_token", list(keys))]  # noqa: E731
    asks = lambda key: [("ingress", "query", [key]), ("egress", "reply", [key])]  # noqa: E731
    role, _, i = cn.partition("-")
    if role == "agent":
        return [*put(k.cmd(i)), *sub(k.state(i), k.ref(i)), *asks(k.join), *token(k.alive_agent(i, "*"))]
    if role == "bridge":
        return [*put(k.state(i)), *sub(k.cmd(i), k.ref(i)), *token(k.alive_vehicle(i))]
    if role == "vehicle":
        return [*put(k.actuators(i)), *sub(k.truth(i)), *token(k.alive_vehicle(i))]
    if role == "planner":
        return [*sub(k.world), *put(k.ref("*"), k.plan), ("ingress", "declare_queryable", [k.goal]), *asks(k.goal),
                ("ingress", "reply", [k.goal]), *token(k.alive_planner)]
    if role == "view":
        return [*sub(k.world), *token(k.alive_view("*"))]
    if role == "user":  # the launcher, `cooplift goal`, a watcher: progress, liveliness, goals
        return [*sub(k.progress), ("ingress", "declare_liveliness_subscriber liveliness_query", [k.alive_all]),
                ("egress", "liveliness_token", [k.alive_all]), *asks(k.goal)]
    return []


def _common(k: Keys) -> list[tuple[str, str, list[str]]]:
    """What every client needs: find and watch the simhost, read the scenario, and learn that its publications
    have subscribers (a publisher that is told of none sends nothing; this reveals that subscriptions exist, never
    data)."""
    any_sim = Keys("*").alive_sim
    return [("ingress", "declare_liveliness_subscriber liveliness_query", [any_sim]),
            ("egress", "liveliness_token", [any_sim]), ("ingress", "query", [k.scenario]),
            ("egress", "reply", [k.scenario]), ("egress", "declare_subscriber declare_queryable", [Keys.ALL])]


def access_control(run: str, folder: str | Path) -> dict:
    """The router's access_control config for this run and the identities in folder."""
    keys = Keys(run)
    rules, subjects, policies = [], [], []
    for cn in identities(folder):
        if cn == "sim":
            continue  # the router's own session
        ids = []
        for n, (flow, messages, exprs) in enumerate([*_common(keys), *_rules_of(cn, keys)]):
            rid = f"{cn}-{n}"
            rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": messages.split(),
                          "key_exprs": exprs})
            ids.append(rid)
        subjects.append({"id": f"s-{cn}", "cert_common_names": [cn]})
        policies.append({"rules": ids, "subjects": [f"s-{cn}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
