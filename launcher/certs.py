"""A throw-away public-key infrastructure for one run: a CA, a certificate per identity, and
random passwords, written with `cryptography` (never home-made crypto). hp-run --secure and the
tests use it; a real deployment brings its own CA and certificates."""
from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from protocol.zenoh_config import PLANNER_IDENTITY, WORKER_IDENTITY, FabricSecurity, ZenohSettings, zenohd_config_file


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


def _write_private(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    os.chmod(path, 0o600)


def make_run_pki(out: Path, names: tuple[str, ...] = ("planner", "worker"),
                 hosts: tuple[str, ...] = ("localhost", "127.0.0.1"), days: int = 30) -> RunPki:
    """Writes ca.pem and, per name, <name>.pem, <name>.key and <name>.password under `out`; every
    certificate is valid for `hosts` (DNS names or IP addresses) as a server and as a client."""
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "hindsight-planner run CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    sans = [x509.IPAddress(ipaddress.ip_address(h)) if _is_ip(h) else x509.DNSName(h) for h in hosts]
    identities, users = {}, []
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .sign(ca_key, hashes.SHA256()))
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_private(out / f"{name}.key", key.private_bytes(serialization.Encoding.PEM,
                                                             serialization.PrivateFormat.PKCS8,
                                                             serialization.NoEncryption()))
        password = secrets.token_urlsafe(24)
        _write_private(out / f"{name}.password", password.encode())
        users.append(f"{name}:{password}")
        identities[name] = Identity(name, out / f"{name}.pem", out / f"{name}.key", out / f"{name}.password")
    _write_private(out / "users.txt", ("\n".join(users) + "\n").encode())
    return RunPki(out / "ca.pem", out / "users.txt", identities)


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


@dataclass
class PkiConfig:
    """A CA, certificates and passwords for a fabric of a separate router (compose's), and the
    router's zenohd configuration. Files already in --out are kept: a restarted stack keeps its
    identities, and a deployment that brings its own CA puts its files there first."""

    out: Path = Path("/pki")
    """Directory to write ca.pem, <identity>.pem/.key/.password, users.txt and router.json5 into."""
    hosts: list[str] = field(default_factory=lambda: ["router", "localhost", "127.0.0.1"])
    """DNS names and addresses the certificates are valid for (the router's service name among them)."""
    listen: str = "tls/0.0.0.0:7447"
    """The router's listen endpoint."""
    prefix: str = "hp"
    """Key-expression prefix the router's access control guards."""


ROUTER_IDENTITY = "router"


def write_fabric_pki(c: PkiConfig) -> Path:
    """Writes what is missing of the PKI, then the router's configuration; returns its path."""
    names = (ROUTER_IDENTITY, PLANNER_IDENTITY, WORKER_IDENTITY)
    out = c.out
    if not (out / "ca.pem").exists():
        make_run_pki(out, names=names, hosts=tuple(c.hosts), days=3650)
    missing = [f"{n}{ext}" for n in names for ext in (".pem", ".key", ".password") if not (out / f"{n}{ext}").exists()]
    if missing or not (out / "users.txt").exists():
        raise FileNotFoundError(f"{out} has a ca.pem but not {', '.join(missing) or 'users.txt'}: bring every file "
                                f"of your own PKI, or empty the directory to have one made")
    router = ZenohSettings(mode="router", listen=[c.listen], security=FabricSecurity(
        tls_ca=out / "ca.pem", tls_cert=out / f"{ROUTER_IDENTITY}.pem", tls_key=out / f"{ROUTER_IDENTITY}.key",
        users_file=out / "users.txt", access_control=True))
    path = out / "router.json5"
    _write_private(path, zenohd_config_file(router, c.prefix).encode())
    return path


def main() -> None:
    import sys

    import tyro

    try:
        path = write_fabric_pki(tyro.cli(PkiConfig, prog="python -m launcher.certs"))
    except (FileNotFoundError, PermissionError) as e:  # a half-brought PKI, a read-only volume: one clear line
        print(f"launcher.certs: {e}", file=sys.stderr)
        sys.exit(2)
    print(f"fabric PKI in {path.parent}; router configuration {path}")


if __name__ == "__main__":
    main()
