"""The HTTPS certificate of the WebXR page: the user's, or one made on first run.

WebXR needs a secure context, so the page and the link's ``wss://`` share one
TLS listener. A certificate given with ``--cert/--key`` is used as it is. Without
one, a self-signed certificate (EC P-256, SHA-256, 825 days) is generated with
the ``cryptography`` package and kept under the user's config folder, so the
headset's one-time "proceed anyway" stays valid across restarts; its key file is
0600. The SHA-256 fingerprint is printed with the URL so the operator can check
what the browser shows before trusting it.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import ipaddress
import os
import socket
import ssl
from dataclasses import dataclass
from pathlib import Path

CERT_NAME = "webxr-cert.pem"
KEY_NAME = "webxr-key.pem"
VALID_DAYS = 825  # the longest lifetime browsers accept for a leaf certificate


class CertificateError(ValueError):
    """A certificate or key that cannot be used (missing, unreadable, not matching)."""


@dataclass(frozen=True)
class Certificate:
    """A certificate and key on disk, and what the operator checks.

    Attributes:
        cert_path, key_path: PEM files.
        fingerprint: SHA-256 of the DER certificate, ``AB:CD:...`` (as browsers show it).
        generated: made by :func:`ensure_certificate` (self-signed), not given by the user.
        names: the DNS names and IP addresses the certificate covers (subjectAltName).
    """

    cert_path: Path
    key_path: Path
    fingerprint: str
    generated: bool
    names: tuple[str, ...]

    def ssl_context(self) -> ssl.SSLContext:
        """A server-side TLS context (TLS 1.2+) with this certificate.

        Raises:
            CertificateError: the files cannot be loaded or do not match.
        """
        ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        try:
            ctx.load_cert_chain(self.cert_path, self.key_path)
        except (OSError, ssl.SSLError) as exc:
            raise CertificateError(f"cannot load the certificate {self.cert_path} with key {self.key_path}: {exc}") from None
        return ctx


def default_config_dir() -> Path:
    """``$XDG_CONFIG_HOME/teleop-rt`` (``~/.config/teleop-rt`` when unset)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "teleop-rt"


def local_names(host: str) -> tuple[str, ...]:
    """The names a headset may use to reach this machine when it binds ``host``."""
    names = ["localhost", "127.0.0.1", "::1"]
    hostname = socket.gethostname()
    if hostname:
        names += [hostname, f"{hostname}.local"]
    if host not in ("", "0.0.0.0", "::", "localhost"):
        names.append(host)
    else:
        try:  # the addresses the resolver knows for this host name (no traffic)
            for info in socket.getaddrinfo(hostname, None):
                names.append(str(info[4][0]).split("%")[0])
        except OSError:
            pass
    return tuple(dict.fromkeys(n for n in names if n))


def _fingerprint(der: bytes) -> str:
    return ":".join(f"{b:02X}" for b in hashlib.sha256(der).digest())


def _load(cert_path: Path, key_path: Path, generated: bool) -> Certificate:
    from cryptography import x509

    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    except (OSError, ValueError) as exc:
        raise CertificateError(f"cannot read the certificate {cert_path}: {exc}") from None
    if not key_path.is_file():
        raise CertificateError(f"no such key file: {key_path}")
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        names = tuple(san.get_values_for_type(x509.DNSName)) + tuple(str(a) for a in san.get_values_for_type(x509.IPAddress))
    except x509.ExtensionNotFound:
        names = ()
    from cryptography.hazmat.primitives.serialization import Encoding

    return Certificate(cert_path, key_path, _fingerprint(cert.public_bytes(Encoding.DER)), generated, names)


def _still_good(path: Path, names: tuple[str, ...]) -> bool:
    """A generated certificate is reused while it is valid for another day and covers every name."""
    from cryptography import x509

    try:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError):
        return False
    if cert.not_valid_after_utc - dt.timedelta(days=1) < dt.datetime.now(dt.UTC):
        return False
    try:
        have = set(_load(path, path, True).names)
    except CertificateError:
        return False
    return set(names) <= have


def generate_certificate(cert_path: Path, key_path: Path, names: tuple[str, ...]) -> None:
    """Write a self-signed certificate for ``names`` (DNS names and IP literals) and its key (0600)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"teleop-rt WebXR ({socket.gethostname() or 'localhost'})")])
    alt: list[x509.GeneralName] = []
    for name in names:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            alt.append(x509.DNSName(name))
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    cert_path.parent.mkdir(parents=True, exist_ok=True)
    key_bytes = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key_bytes)
    os.chmod(key_path, 0o600)  # an existing file keeps its mode through O_CREAT
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def ensure_certificate(
    cert: Path | None = None, key: Path | None = None, config_dir: Path | None = None, host: str = "127.0.0.1"
) -> Certificate:
    """The user's certificate (both paths given), else the generated one (made or renewed when needed).

    Raises:
        CertificateError: only one of ``cert`` / ``key`` given, or the files are unusable.
    """
    if (cert is None) != (key is None):
        raise CertificateError("give both --cert and --key, or neither (a certificate is then generated)")
    if cert is not None and key is not None:
        found = _load(Path(cert), Path(key), generated=False)
        found.ssl_context()  # fail now, with the file names, rather than at the first connection
        return found
    folder = Path(config_dir) if config_dir is not None else default_config_dir()
    cert_path, key_path = folder / CERT_NAME, folder / KEY_NAME
    names = local_names(host)
    if not (key_path.is_file() and _still_good(cert_path, names)):
        generate_certificate(cert_path, key_path, names)
    return _load(cert_path, key_path, generated=True)
