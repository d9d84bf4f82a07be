"""A throw-away public-key infrastructure for one run: a CA, a certificate per identity, and
random passwords, written with `cryptography` (never home-made crypto). hp-run --secure and the
tests use it; a real deployment brings its own CA and certificates."""
from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID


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
