"""Mutual TLS for a run's bus: a certificate authority of your own, a server certificate for the
router and one client certificate per Zenoh user, and the Zenoh settings that use them.

``fewhug credentials OUT --tls DIR`` writes, in DIR (keys mode 0600, never replaced without --force):

- ``ca.pem`` (every host) and ``ca.key`` (the CA's key: keep it off the other hosts);
- ``router.pem`` / ``router.key``: the router's server certificate, for the names clients connect to;
- ``<user>.pem`` / ``<user>.key`` per user, common name = the Zenoh user name (``fewhug-learner``), so the
  router's access rules can name it (``cert_common_names``, ``fewhug.bus.access``).

With ``bus.tls_dir`` set the router listens on ``tls/...``, takes only clients whose certificate the CA
signed, and every client checks the router's certificate and presents the one of the user it connects as.
"""

from __future__ import annotations

import datetime
import ipaddress
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from fewhug import atomic
from fewhug.config import ConfigError

log = logging.getLogger("fewhug.bus")

CA = "ca"
ROUTER = "router"
DEFAULT_ROUTER_HOSTS = ("localhost", "127.0.0.1")
VALID_DAYS = 825
"""How long the certificates hold (make new ones with ``fewhug credentials --force`` before then)."""


class TlsError(ConfigError):
    """A TLS folder that cannot be used (its message names the file and what is wrong)."""


def cert_file(tls_dir: str | Path, name: str) -> Path:
    return Path(tls_dir) / f"{name}.pem"


def key_file(tls_dir: str | Path, name: str) -> Path:
    return Path(tls_dir) / f"{name}.key"


# -- making the certificates ---------------------------------------------------------------------
def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _name(common_name: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "FewHug"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _san(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _certificate(common_name: str, key, issuer_name, issuer_key, *, ca: bool = False, usage=None, hosts=()):
    """A certificate for ``key`` signed by ``issuer_key``: the CA's own (``ca``), or a leaf for TLS
    ``usage`` (server or client authentication), naming ``hosts`` as its subject alternative names."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (x509.CertificateBuilder()
               .subject_name(_name(common_name)).issuer_name(issuer_name).public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))  # hosts whose clocks differ a little
               .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False))
    if ca:
        builder = builder.add_extension(x509.KeyUsage(
            digital_signature=False, content_commitment=False, key_encipherment=False, data_encipherment=False,
            key_agreement=False, key_cert_sign=True, crl_sign=True, encipher_only=False, decipher_only=False),
            critical=True)
    else:
        builder = (builder
                   .add_extension(x509.KeyUsage(
                       digital_signature=True, content_commitment=False, key_encipherment=False,
                       data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
                       encipher_only=False, decipher_only=False), critical=True)
                   .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
                   .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_key.public_key()),
                                  critical=False))
    if hosts:
        builder = builder.add_extension(x509.SubjectAlternativeName([_san(h) for h in hosts]), critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def _write(tls_dir: Path, name: str, key, cert) -> None:
    from cryptography.hazmat.primitives import serialization

    key_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
    atomic.write_text(key_file(tls_dir, name), key_pem.decode(), mode=0o600)
    atomic.write_text(cert_file(tls_dir, name), cert.public_bytes(serialization.Encoding.PEM).decode(), mode=0o644)


def router_hosts_with_defaults(extra: Iterable[str] = ()) -> list[str]:
    """The names the router's certificate holds: localhost, 127.0.0.1 and ``extra``."""
    return list(dict.fromkeys([*DEFAULT_ROUTER_HOSTS, *extra]))


def planned_files(tls_dir: str | Path, users: Iterable[str]) -> list[Path]:
    """Every file ``write_certificates`` writes for these users."""
    return [f(tls_dir, name) for name in (CA, ROUTER, *users) for f in (cert_file, key_file)]


def existing_files(tls_dir: str | Path) -> list[Path]:
    """The certificates and keys already in ``tls_dir`` (``write_certificates`` replaces them only with force)."""
    return sorted(p for p in Path(tls_dir).glob("*") if p.suffix in (".pem", ".key")) if Path(tls_dir).is_dir() else []


def write_certificates(tls_dir: str | Path, users: Iterable[str], router_hosts: Iterable[str] = (),
                       force: bool = False) -> list[Path]:
    """A new CA, the router's certificate (for ``localhost``, ``127.0.0.1`` and ``router_hosts``) and a
    client certificate per user, in ``tls_dir``; the files written. A folder that holds certificates already
    is written to only with ``force`` (then every host needs the new ones)."""
    from cryptography.x509.oid import ExtendedKeyUsageOID

    tls_dir, users = Path(tls_dir), list(users)
    for user in users:
        if user in (CA, ROUTER) or not user or "/" in user:
            raise TlsError(f"{user!r} cannot be a certificate's user name")
    present = existing_files(tls_dir)
    if present and not force:
        raise TlsError(f"{tls_dir} holds certificates already ({present[0].name}, ...; --force replaces them, every "
                       f"host then needs the new ones)")
    tls_dir.mkdir(parents=True, exist_ok=True)
    hosts = router_hosts_with_defaults(router_hosts)
    ca_key = _new_key()
    ca_cert = _certificate("FewHug bus CA", ca_key, _name("FewHug bus CA"), ca_key, ca=True)
    _write(tls_dir, CA, ca_key, ca_cert)
    router_key = _new_key()
    _write(tls_dir, ROUTER, router_key, _certificate("fewhug-router", router_key, ca_cert.subject, ca_key,
                                                     usage=ExtendedKeyUsageOID.SERVER_AUTH, hosts=hosts))
    for user in users:
        user_key = _new_key()
        _write(tls_dir, user, user_key, _certificate(user, user_key, ca_cert.subject, ca_key,
                                                     usage=ExtendedKeyUsageOID.CLIENT_AUTH))
    return planned_files(tls_dir, users)


# -- using them ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TlsFiles:
    """What one process needs for mutual TLS: the CA that vouches for the other side, and its own
    certificate and key (the router's server certificate, or a client's of its user)."""

    ca: Path
    certificate: Path
    private_key: Path


def files_for(tls_dir: str | Path, name: str) -> TlsFiles:
    """The files of ``name`` (``ROUTER``, or a Zenoh user name) in ``tls_dir``; a TlsError naming what is missing."""
    files = TlsFiles(cert_file(tls_dir, CA), cert_file(tls_dir, name), key_file(tls_dir, name))
    missing = [str(p) for p in (files.ca, files.certificate, files.private_key) if not p.is_file()]
    if missing:
        raise TlsError(f"bus.tls_dir: {', '.join(missing)} missing (fewhug credentials OUT --tls {tls_dir} makes "
                       f"them; copy each host its own user's .pem and .key with ca.pem)")
    return files


def zenoh_settings(files: TlsFiles, listening: bool) -> dict[str, object]:
    """Zenoh's ``transport/link/tls`` settings for mutual TLS: a router (``listening``) asks every client for a
    certificate from the CA; a client checks the router's certificate (and its name) and presents its own."""
    side = "listen" if listening else "connect"
    return {"root_ca_certificate": str(files.ca), f"{side}_certificate": str(files.certificate),
            f"{side}_private_key": str(files.private_key), "enable_mtls": True,
            **({} if listening else {"verify_name_on_connect": True})}


# -- plain TCP across hosts ------------------------------------------------------------------------
def is_loopback(host: str) -> bool:
    """Whether a host name or address stays on this machine (names other than localhost count as not)."""
    host = host.strip("[]")
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def plain_tcp_warning(endpoint: str | None) -> str | None:
    """The warning for a Zenoh endpoint that carries the bus in clear beyond this machine, or None."""
    if not endpoint or not endpoint.startswith("tcp/"):
        return None
    address = endpoint[len("tcp/"):].split("?")[0].split("#")[0]  # (Zenoh: proto/address?metadata#config)
    host = address.rsplit(":", 1)[0]
    if is_loopback(host):
        return None
    return (f"{endpoint} is plain TCP to another host: passwords and every message travel in clear; use TLS "
            f"(fewhug credentials OUT --tls DIR, then --bus.tls-dir DIR and tls/HOST:PORT; deploy/README.md, 'TLS')")


_warned = False


def warn_if_plain_tcp(endpoint: str | None) -> None:
    """Log ``plain_tcp_warning`` once per process (every role's bus goes through here)."""
    global _warned
    warning = plain_tcp_warning(endpoint)
    if warning and not _warned:
        _warned = True
        log.warning(warning)
