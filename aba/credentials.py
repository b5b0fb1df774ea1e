"""``aba credentials``: the secrets a deployment with access control and TLS needs, made locally.

* one ``user:password`` file per role (robot, brain, expert, monitor: what
  :func:`aba_runtime.transport.load_credentials` reads) and ``users``, the router's dictionary of
  them (``deploy/zenohd.json5``: ``/run/secrets/zenoh_users``);
* with ``--tls``: a certificate authority (``ca.pem``; its key ``ca.key`` stays here, only to sign
  more certificates) and the router's certificate and key (``router.pem``, ``router.key``) for the
  given host names and addresses, ECDSA P-256, made with the ``cryptography`` package.

Every file is written readable by its owner only (0600, also when ``--force`` replaces a file; a
symlink in its place is replaced, not followed); existing files are kept unless ``--force``.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from collections.abc import Sequence
from pathlib import Path

import typer

from aba_runtime.transport import ROLES

#: the roles of the deployment: the services' (aba_runtime.transport.ROLES) and the read-only tools'
ALL_ROLES = (*sorted(set(ROLES.values())), "monitor")
DEFAULT_HOSTS = ("127.0.0.1", "localhost", "zenohd")


def _write_private(path: Path, data: bytes) -> None:
    """``data`` into ``path``, mode 0600 whatever was there: written to a new file beside it, then
    renamed over it, so an existing file's mode is not kept and a symlink is replaced, never followed."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o600)  # whatever the umask
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_credentials(out: Path) -> list[Path]:
    """Random credentials per role and the router's dictionary; the files written."""
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"{r}:{secrets.token_urlsafe(24)}" for r in ALL_ROLES]
    for role, line in zip(ALL_ROLES, lines, strict=True):
        _write_private(out / role, (line + "\n").encode())
    _write_private(out / "users", ("\n".join(lines) + "\n").encode())
    return [out / r for r in ALL_ROLES] + [out / "users"]


def write_tls(out: Path, hosts: Sequence[str] = DEFAULT_HOSTS, days: int = 365) -> list[Path]:
    """A CA and a router certificate valid for ``hosts`` (names or IP addresses); the files written."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    until = now + datetime.timedelta(days=days)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("aba deployment CA")).issuer_name(name("aba deployment CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                       key_encipherment=False, data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(name(hosts[0])).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(until)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    out.mkdir(parents=True, exist_ok=True)
    files = {"ca.pem": ca.public_bytes(serialization.Encoding.PEM), "ca.key": pem_key(ca_key),
             "router.pem": cert.public_bytes(serialization.Encoding.PEM), "router.key": pem_key(key)}
    for fname, data in files.items():
        _write_private(out / fname, data)
    return [out / f for f in files]


def command(
    out: Path = typer.Option(Path("secrets"), help="folder to write the files into (kept out of git)"),
    tls: bool = typer.Option(False, "--tls", help="also a CA and the router's TLS certificate and key"),
    host: list[str] = typer.Option(list(DEFAULT_HOSTS), "--host",
                                   help="a name or address the router's certificate is valid for (repeatable)"),
    days: int = typer.Option(365, min=1, max=3650, help="validity of the certificates"),
    force: bool = typer.Option(False, "--force", help="replace files that exist"),
) -> None:
    """Make random credentials for a router with access control — one `user:password` file per role
    (robot, brain, expert, monitor) and `users`, the router's dictionary — and with --tls a CA and
    the router's certificate; every file readable by you only."""
    names = [*ALL_ROLES, "users", *(("ca.pem", "ca.key", "router.pem", "router.key") if tls else ())]
    existing = [str(out / n) for n in names if (out / n).exists()]
    if existing and not force:
        raise typer.BadParameter(f"{', '.join(existing)} exist(s); pass --force to replace", param_hint="--out")
    files = write_credentials(out) + (write_tls(out, host, days) if tls else [])
    typer.echo(f"wrote {', '.join(str(f) for f in files)}")
