"""The fabric's public-key infrastructure, written with `cryptography` (never home-made crypto): a CA,
one certificate, key and password per identity, the router's `user:password` file.

Every process has an identity of its own (its certificate's common name is its user name): each worker
(its worker id), the planner, the router, each controller (hp-query, hp-run's status watcher). A server
(the router, the planner when it is the router) gets a certificate for serverAuth valid for its host
names; every other identity a clientAuth certificate with no host names, so its key cannot pose as the
router. hp-run --secure and the tests make a throw-away one per run (`make_run_pki`, the CA key is not
kept); compose's `pki` service keeps its CA key in a volume of its own and renews the certificates that
are near their end at every start (`write_fabric_pki`, docs/security.md)."""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
import sys
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from protocol import keys
from protocol.zenoh_config import (
    PLANNER_IDENTITY,
    QUERY_IDENTITY,
    FabricSecurity,
    ZenohSettings,
    zenohd_config_file,
)

ROUTER_IDENTITY = "router"
CA_NAME = "hindsight-planner fabric CA"


@dataclass(frozen=True)
class Identity:
    name: str  # certificate common name and user name
    cert: Path
    key: Path
    password_file: Path


@dataclass(frozen=True)
class RunPki:
    ca: Path
    users_file: Path  # `user:password` lines, for the router
    identities: dict[str, Identity]


def write_private(path: Path, data: bytes) -> None:
    """Writes a secret: the file is created with mode 0600 (never readable by others, not even for the moment
    between creating and chmod-ing it), and a file already there is truncated and set to 0600 first."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        os.fchmod(fd, 0o600)  # a file that existed keeps its old mode through O_CREAT
        os.write(fd, data)
    finally:
        os.close(fd)


def _pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def make_ca(days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    now = _now()
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def issue(
    ca_key: ec.EllipticCurvePrivateKey,
    ca: x509.Certificate,
    name: str,
    *,
    server_hosts: tuple[str, ...] = (),
    client: bool = True,
    days: int = 30,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A leaf certificate for `name` (its common name): serverAuth for `server_hosts` (DNS names or IP
    addresses) if any, clientAuth if `client`; a client-only certificate names no host."""
    keys.check_chunk(name, "identity")
    if not server_hosts and not client:
        raise ValueError(f"{name}: a certificate must be for a server, a client or both")
    now = _now()
    end = min(now + datetime.timedelta(days=days), ca.not_valid_after_utc)  # never outlives its CA
    key = ec.generate_private_key(ec.SECP256R1())
    usages = ([ExtendedKeyUsageOID.SERVER_AUTH] if server_hosts else []) + (
        [ExtendedKeyUsageOID.CLIENT_AUTH] if client else []
    )
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=False,
                crl_sign=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
    )
    if server_hosts:
        sans = [x509.IPAddress(ipaddress.ip_address(h)) if _is_ip(h) else x509.DNSName(h) for h in server_hosts]
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def make_run_pki(
    out: Path,
    servers: dict[str, tuple[str, ...]] | None = None,
    clients: tuple[str, ...] = ("worker-0",),
    days: int = 30,
) -> RunPki:
    """A throw-away PKI in `out`: ca.pem and, per identity, <name>.pem, <name>.key and <name>.password, and
    users.txt. `servers`: identity -> the host names it serves on (default: the planner on localhost); an
    identity in both `servers` and `clients` gets one certificate for both. The CA key is not kept."""
    servers = {PLANNER_IDENTITY: ("localhost", "127.0.0.1")} if servers is None else servers
    out.mkdir(parents=True, exist_ok=True)
    ca_key, ca = make_ca(days)
    (out / "ca.pem").write_bytes(_pem(ca))
    identities, users = {}, []
    for name in dict.fromkeys([*servers, *clients]):
        key, cert = issue(
            ca_key, ca, name, server_hosts=tuple(servers.get(name, ())), client=name in clients, days=days
        )
        ident = Identity(name, out / f"{name}.pem", out / f"{name}.key", out / f"{name}.password")
        ident.cert.write_bytes(_pem(cert))
        write_private(ident.key, _key_pem(key))
        password = secrets.token_urlsafe(24)
        write_private(ident.password_file, password.encode())
        users.append(f"{name}:{password}")
        identities[name] = ident
    write_private(out / "users.txt", ("\n".join(users) + "\n").encode())
    return RunPki(out / "ca.pem", out / "users.txt", identities)


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


@dataclass
class PkiConfig:
    """The fabric's PKI for a separate router (compose's), one directory per identity, and the router's zenohd
    configuration. Kept across restarts: the CA and each identity stay; a certificate near its end (or missing)
    is issued again from the kept CA key. A deployment that brings its own CA puts every file there first."""

    out: Path = Path("/pki")
    """Directory holding ca/ (the CA's certificate and key) and one directory per identity: router/, planner/,
    one per worker identity, hp-query/ (each: ca.pem, <identity>.pem/.key/.password; router/ also users.txt and
    router.json5)."""
    router_hosts: list[str] = field(default_factory=lambda: ["router", "localhost", "127.0.0.1"])
    """DNS names and addresses the router's certificate is valid for (its compose service name among them)."""
    planner_hosts: list[str] = field(default_factory=lambda: ["planner"])
    """DNS names and addresses the planner's certificate is valid for as a server."""
    listen: str = "tls/0.0.0.0:7447"
    """The router's listen endpoint."""
    prefix: str = "hp"
    """Key-expression prefix the router's access control guards."""
    ca_days: int = 1825
    """Lifetime of a new CA in days (its end is the end of every certificate it signed)."""
    cert_days: int = 90
    """Lifetime of a new identity certificate in days."""
    renew_days: int = 30
    """Issue a certificate again when it has fewer days than this left."""
    worker_identities: list[str] = field(default_factory=list)
    """Agent workers, one identity each, named by its worker id (the agent's --worker-id): the router lets each
    announce, and serve the replay of, that worker id only."""
    owners: list[str] = field(default_factory=list)
    """identity:uid pairs, e.g. planner:10001: that identity's directory and files belong to that user (run as root)."""
    max_payload_bytes: int = 1 << 20
    """The largest payload the fabric carries: the router drops longer messages (its receive limit)."""


@dataclass(frozen=True)
class FabricRole:
    name: str
    server_hosts: tuple[str, ...]
    client: bool


def fabric_roles(c: PkiConfig) -> list[FabricRole]:
    names = [ROUTER_IDENTITY, PLANNER_IDENTITY, *c.worker_identities, QUERY_IDENTITY]
    if len(set(names)) != len(names):
        raise ValueError(f"identities must differ: {sorted({n for n in names if names.count(n) > 1})} given twice")
    return [
        FabricRole(ROUTER_IDENTITY, tuple(c.router_hosts), False),
        FabricRole(PLANNER_IDENTITY, tuple(c.planner_hosts), True),
        *(FabricRole(name, (), True) for name in c.worker_identities),
        FabricRole(QUERY_IDENTITY, (), True),
    ]


def _expiring(cert_path: Path, ca: x509.Certificate, renew_days: int) -> str | None:
    """Why the certificate at cert_path must be issued again, or None."""
    if not cert_path.is_file():
        return "missing"
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    if cert.issuer != ca.subject:
        return "issued by another CA"
    left = cert.not_valid_after_utc - _now()
    if left < datetime.timedelta(days=renew_days):
        return f"{max(0, left.days)} days left"
    return None


def write_fabric_pki(c: PkiConfig, log=print) -> Path:
    """Makes or renews what the fabric needs (see PkiConfig), then the router's configuration; returns its path."""
    out = c.out
    ca_dir = out / "ca"
    ca_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(ca_dir, 0o700)
    ca_pem, ca_key_path = ca_dir / "ca.pem", ca_dir / "ca.key"
    if not ca_pem.exists():
        ca_key, ca = make_ca(c.ca_days)
        write_private(ca_key_path, _key_pem(ca_key))
        ca_pem.write_bytes(_pem(ca))
        log(f"new CA, valid until {ca.not_valid_after_utc:%Y-%m-%d}")
    else:
        ca = x509.load_pem_x509_certificate(ca_pem.read_bytes())
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), None) if ca_key_path.exists() else None
    roles = fabric_roles(c)
    owners = dict(_owner(o) for o in c.owners)
    unknown = set(owners) - {r.name for r in roles}
    if unknown:
        raise ValueError(f"--owners names identities the fabric does not have: {sorted(unknown)}")
    users = []
    for role in roles:
        d = out / role.name
        d.mkdir(parents=True, exist_ok=True)
        cert, key, password = d / f"{role.name}.pem", d / f"{role.name}.key", d / f"{role.name}.password"
        why = _expiring(cert, ca, c.renew_days) or (None if key.exists() else "no key")
        if why is not None:
            if ca_key is None:
                raise FileNotFoundError(
                    f"{cert} must be issued again ({why}) but {ca_key_path} is not there: bring "
                    f"every identity's files of your own PKI, or empty {out} to have one made"
                )
            new_key, new_cert = issue(
                ca_key, ca, role.name, server_hosts=role.server_hosts, client=role.client, days=c.cert_days
            )
            write_private(key, _key_pem(new_key))
            cert.write_bytes(_pem(new_cert))
            log(f"{role.name}: certificate issued ({why}), valid until {new_cert.not_valid_after_utc:%Y-%m-%d}")
        if not password.exists():
            write_private(password, secrets.token_urlsafe(24).encode())
        (d / "ca.pem").write_bytes(ca_pem.read_bytes())
        users.append(f"{role.name}:{password.read_text().strip()}")
    router_dir = out / ROUTER_IDENTITY
    write_private(router_dir / "users.txt", ("\n".join(users) + "\n").encode())
    mount = Path("/pki") / ROUTER_IDENTITY  # where the router's container sees its directory
    router = ZenohSettings(
        mode="router",
        listen=[c.listen],
        security=FabricSecurity(
            tls_ca=mount / "ca.pem",
            tls_cert=mount / f"{ROUTER_IDENTITY}.pem",
            tls_key=mount / f"{ROUTER_IDENTITY}.key",
            users_file=mount / "users.txt",
            access_control=True,
            planner_identity=PLANNER_IDENTITY,
            worker_identities=list(c.worker_identities),
            controller_identities=[QUERY_IDENTITY],
        ),
    )
    path = router_dir / "router.json5"
    write_private(path, zenohd_config_file(router, c.prefix, c.max_payload_bytes).encode())
    if os.geteuid() == 0:  # each service reads its own directory only (it runs as its own user)
        for role in roles:
            uid = owners.get(role.name, 0)
            d = out / role.name
            for p in [d, *d.iterdir()]:
                os.chown(p, uid, uid)
            os.chmod(d, 0o700)
    return path


def _owner(text: str) -> tuple[str, int]:
    name, sep, uid = text.partition(":")
    if not sep or not uid.isdigit():
        raise ValueError(f"--owners takes identity:uid pairs, got {text!r}")
    return name, int(uid)


def main() -> None:
    import tyro

    try:
        path = write_fabric_pki(
            tyro.cli(PkiConfig, prog="python -m launcher.certs"),
            log=lambda msg: print(f"launcher.certs: {msg}", flush=True),
        )
    except (FileNotFoundError, PermissionError, ValueError) as e:  # a half-brought PKI, a read-only volume: one line
        print(f"launcher.certs: {e}", file=sys.stderr)
        sys.exit(2)
    print(f"fabric PKI in {path.parent.parent}; router configuration {path}")


if __name__ == "__main__":
    main()
