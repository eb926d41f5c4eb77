"""TLS for the dashboard: a site's own certificate, or a local CA and a server certificate it signs.

Off loopback the dashboard serves over TLS. A site with its own PKI passes its certificate and key
(:func:`site_tls`). Everyone else gets :func:`local_tls`: a certificate authority made once into a
state directory, installed once on each tablet, and a server certificate signed by it for every
name and address the dashboard serves on (:func:`served_addresses`), reused across restarts and
reissued when the addresses change or it nears its end.

What browsers ask of a certificate, and so what is made here:

* the names in subjectAltName only, a DNS name as ``dNSName`` and an address as ``iPAddress``
  (RFC 6125 sec. 6.4.4; Chrome ignores the subject's common name since version 58);
* ``extendedKeyUsage`` ``id-kp-serverAuth`` and a validity of at most 825 days for a certificate
  under a CA the user installed (Apple, "Requirements for trusted certificates in iOS 13 and
  macOS 10.15", HT210176); at most 398 days for any publicly trusted one (CA/Browser Forum
  Baseline Requirements 6.3.2), which Safari also applies to others, so 397 days here;
* ``basicConstraints`` cA on the authority and off on the server certificate, ``keyUsage``
  keyCertSign on the one and digitalSignature on the other, subject and authority key
  identifiers linking the two (RFC 5280 sec. 4.2.1.1, 4.2.1.2, 4.2.1.3, 4.2.1.9);
* ECDSA P-256 with SHA-256 (every current browser and TLS 1.2/1.3 stack speaks it).

The keys are written 0600 into a 0700 directory, each by a write to a temporary file and a rename,
so a crash leaves the old file or the new one and never half of one.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import ipaddress
import logging
import os
import socket
import ssl
import stat
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from cryptography import x509
from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed448, ed25519, rsa
from cryptography.hazmat.primitives.asymmetric.types import CertificateIssuerPrivateKeyTypes
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from ..core.errors import NptsRollError

log = logging.getLogger(__name__)

#: File names inside the state directory.
CA_CERT: Final = "ca.pem"
CA_KEY: Final = "ca-key.pem"
SERVER_CERT: Final = "server.pem"
SERVER_KEY: Final = "server-key.pem"
LOCK: Final = ".tls.lock"

#: Validity of the local CA: long, since every tablet must install it again when it changes.
CA_VALIDITY: Final = dt.timedelta(days=3650)
#: Validity of the server certificate (at most 398 days: CA/Browser Forum BR 6.3.2; Safari).
SERVER_VALIDITY: Final = dt.timedelta(days=397)
#: A server certificate this close to its end is reissued at the next start.
RENEW_BEFORE: Final = dt.timedelta(days=30)
#: Start of validity set back by this much, for a tablet whose clock is a little behind.
BACKDATE: Final = dt.timedelta(minutes=5)


class TlsError(NptsRollError):
    """A certificate or key that cannot be used: missing, unreadable, mismatched, expired."""


@dataclass(frozen=True)
class TlsMaterial:
    """What the dashboard serves TLS with.

    ``ca_cert_path`` and ``ca_fingerprint_sha256`` name the local CA a tablet installs (``None``
    for a site's own certificate, whose CA the site's devices already trust); ``generated`` says
    the local CA made the certificate; ``not_after`` is the end of the server certificate (UTC).
    """

    cert_path: Path
    key_path: Path
    ca_cert_path: Path | None
    ca_fingerprint_sha256: str | None
    generated: bool
    not_after: dt.datetime


# -- reading --------------------------------------------------------------------------------


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise TlsError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise TlsError(f"{what} {path} is a directory, not a PEM file") from None
    except OSError as exc:
        raise TlsError(f"cannot read {what} {path}: {exc.strerror}") from None


def _load_certs(data: bytes, path: Path, what: str) -> list[x509.Certificate]:
    try:
        certs = x509.load_pem_x509_certificates(data)
    except ValueError:
        raise TlsError(f"{what} {path} is not a PEM certificate (-----BEGIN CERTIFICATE-----)") from None
    return certs


def _load_key(data: bytes, path: Path, what: str) -> CertificateIssuerPrivateKeyTypes:
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise TlsError(f"{what} {path} is encrypted: the dashboard needs it without a passphrase "
                       f"(`openssl pkey -in {path} -out KEY`), readable by its user only") from None
    except (ValueError, UnsupportedAlgorithm):
        raise TlsError(f"{what} {path} is not a PEM private key (-----BEGIN PRIVATE KEY-----)") from None
    if not isinstance(key, (ec.EllipticCurvePrivateKey, rsa.RSAPrivateKey, ed25519.Ed25519PrivateKey,
                            ed448.Ed448PrivateKey)):
        raise TlsError(f"{what} {path} holds a {type(key).__name__}, which a TLS server cannot use")
    return key


def _spki(public_key: object) -> bytes:
    return public_key.public_bytes(  # type: ignore[attr-defined]
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)


def _key_matches(key: CertificateIssuerPrivateKeyTypes, cert: x509.Certificate) -> bool:
    return _spki(key.public_key()) == _spki(cert.public_key())


def _utc(now: dt.datetime | None) -> dt.datetime:
    if now is None:
        return dt.datetime.now(dt.UTC)
    return now.replace(tzinfo=dt.UTC) if now.tzinfo is None else now.astimezone(dt.UTC)


def ca_fingerprint(cert_pem: bytes | str) -> str:
    """SHA-256 of the (first) certificate's DER, as browsers and ``openssl x509 -fingerprint``
    show it: upper-case hex pairs joined by colons."""
    data = cert_pem.encode() if isinstance(cert_pem, str) else cert_pem
    try:
        cert = x509.load_pem_x509_certificates(data)[0]
    except ValueError:
        raise TlsError("not a PEM certificate (-----BEGIN CERTIFICATE-----)") from None
    return ":".join(f"{b:02X}" for b in cert.fingerprint(hashes.SHA256()))


def certificate_hosts(cert: x509.Certificate | Path) -> list[str]:
    """The DNS names and IP addresses of a certificate's subjectAltName (lower case, in order):
    what a browser accepts it for. ``cert`` may be a PEM file (the first certificate in it)."""
    if not isinstance(cert, x509.Certificate):
        path = Path(cert)
        cert = _load_certs(_read(path, "the certificate"), path, "the certificate")[0]
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    names = [n.lower() for n in san.get_values_for_type(x509.DNSName)]
    return names + [str(a) for a in san.get_values_for_type(x509.IPAddress)]


# -- a site's own certificate ---------------------------------------------------------------


def site_tls(cert: Path, key: Path, *, now: dt.datetime | None = None) -> TlsMaterial:
    """A site's own certificate (PEM, the server's first, then any intermediates) and its key
    (PEM, unencrypted). Refused: a file that cannot be read or parsed, a key that is not the
    certificate's, a certificate not yet valid or expired."""
    cert, key = Path(cert), Path(key)
    chain = _load_certs(_read(cert, "the TLS certificate (--tls-cert)"), cert, "the TLS certificate (--tls-cert)")
    private = _load_key(_read(key, "the TLS key (--tls-key)"), key, "the TLS key (--tls-key)")
    leaf = chain[0]
    if not _key_matches(private, leaf):
        raise TlsError(f"the TLS key {key} is not the key of the certificate {cert} "
                       "(compare `openssl x509 -noout -pubkey -in CERT` with `openssl pkey -pubout -in KEY`)")
    at = _utc(now)
    if at >= leaf.not_valid_after_utc:
        raise TlsError(f"the TLS certificate {cert} expired on {leaf.not_valid_after_utc:%Y-%m-%d %H:%M} UTC: "
                       "ask for a new one, or leave out --tls-cert/--tls-key for the local CA")
    if at < leaf.not_valid_before_utc:
        raise TlsError(f"the TLS certificate {cert} is valid only from {leaf.not_valid_before_utc:%Y-%m-%d %H:%M} UTC: "
                       "is this machine's clock right?")
    if not certificate_hosts(leaf):
        log.warning("the TLS certificate %s has no subjectAltName: browsers will refuse it", cert)
    with contextlib.suppress(OSError):
        if os.stat(key).st_mode & 0o077:
            log.warning("the TLS key %s is open to other users: chmod 600 %s", key, key)
    material = TlsMaterial(cert_path=cert, key_path=key, ca_cert_path=None, ca_fingerprint_sha256=None,
                           generated=False, not_after=leaf.not_valid_after_utc)
    server_ssl_context(material)  # what OpenSSL itself refuses (a key type, a chain order) is said now
    return material


# -- the local CA ---------------------------------------------------------------------------

#: What the local CA may vouch for besides the exact names and addresses served when it was made
#: (its nameConstraints, RFC 5280 sec. 4.2.1.10): ``localhost`` and mDNS names (``.local``,
#: RFC 6762); loopback, private (RFC 1918), shared (RFC 6598), link-local and unique-local IPv6
#: (RFC 4193) addresses. No public name or address: whoever got the CA's key could not pose as
#: another site to a tablet that installed it.
LOCAL_DOMAINS: Final = ("localhost", "local")
LOCAL_RANGES: Final = ("127.0.0.0/8", "10.0.0.0/8", "172.16.0.0/12", "192.168.0.0/16", "100.64.0.0/10",
                       "169.254.0.0/16", "::1/128", "fc00::/7", "fe80::/10")


def _name_constraints(names: list[x509.GeneralName]) -> x509.NameConstraints:
    permitted: list[x509.GeneralName] = [x509.DNSName(d) for d in LOCAL_DOMAINS]
    permitted += [x509.IPAddress(ipaddress.ip_network(r)) for r in LOCAL_RANGES]
    for name in names:
        if isinstance(name, x509.DNSName):
            if not _permitted(name, permitted):
                permitted.append(name)
        elif isinstance(name, x509.IPAddress) and not _permitted(name, permitted):
            ip = name.value
            permitted.append(x509.IPAddress(ipaddress.ip_network(f"{ip}/{ip.max_prefixlen}")))
    return x509.NameConstraints(permitted_subtrees=permitted, excluded_subtrees=None)


def _permitted(name: x509.GeneralName, permitted: Sequence[x509.GeneralName]) -> bool:
    """Whether ``name`` falls within one of the ``permitted`` subtrees (RFC 5280 sec. 4.2.1.10)."""
    for tree in permitted:
        if isinstance(name, x509.DNSName) and isinstance(tree, x509.DNSName):
            value, base = name.value.lower(), tree.value.lower().lstrip(".")
            if value == base or value.endswith("." + base):
                return True
        elif isinstance(name, x509.IPAddress) and isinstance(tree, x509.IPAddress):
            network = tree.value
            if isinstance(network, (ipaddress.IPv4Network, ipaddress.IPv6Network)) and name.value in network:
                return True
    return False


def _check_ca_reach(ca: x509.Certificate, names: list[x509.GeneralName], state_dir: Path) -> None:
    """TlsError when the CA's name constraints leave out a name or address to be served."""
    try:
        constraints = ca.extensions.get_extension_for_class(x509.NameConstraints).value
    except x509.ExtensionNotFound:
        return  # a CA made before constraints: it vouches for any name, as it always did
    outside = [str(n.value) for n in names if not _permitted(n, constraints.permitted_subtrees or [])]
    if outside:
        raise TlsError(f"the local CA of {state_dir} may vouch only for the names and addresses it was made for, and "
                       f"{', '.join(outside)} is not one: give the dashboard a certificate of the site's own "
                       f"(--tls-cert/--tls-key), or move {state_dir} aside to make a new CA (every tablet must then "
                       "install it again)")


def _normal_hosts(hosts: Sequence[str]) -> list[x509.GeneralName]:
    """subjectAltName entries of ``hosts``: an address as iPAddress, anything else as dNSName;
    brackets and an IPv6 zone are dropped, names lower-cased, duplicates removed."""
    out: list[x509.GeneralName] = []
    for raw in hosts:
        host = raw.strip().strip("[]").split("%", 1)[0].rstrip(".").lower()
        if not host:
            continue
        name: x509.GeneralName
        try:
            name = x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            if any(c.isspace() or c in "/:@" for c in host):
                raise TlsError(f"{raw!r} is neither a host name nor an IP address") from None
            try:
                name = x509.DNSName(host.encode("idna").decode("ascii"))
            except UnicodeError:
                raise TlsError(f"{raw!r} is not a valid host name") from None
        if name not in out:
            out.append(name)
    if not out:
        raise TlsError("a server certificate needs at least one host name or address")
    return out


def _names_of(cert: x509.Certificate) -> list[x509.GeneralName]:
    try:
        return list(cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value)
    except x509.ExtensionNotFound:
        return []


def _check_private(path: Path) -> None:
    """A key in the state directory that others can read was not left so by this module: refuse."""
    mode = os.stat(path).st_mode
    if mode & 0o077:
        raise TlsError(f"{path} is open to other users (mode {stat.filemode(mode)}): chmod 600 {path}")


def _prepare_dir(state_dir: Path) -> None:
    try:
        state_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise TlsError(f"cannot make the state directory {state_dir}: {exc.strerror}") from None
    st = os.stat(state_dir)
    if not stat.S_ISDIR(st.st_mode):
        raise TlsError(f"the state directory {state_dir} is not a directory")
    if st.st_mode & 0o022:
        raise TlsError(f"the state directory {state_dir} is writable by other users, who could put their own "
                       f"certificate in it: chmod 700 {state_dir}")
    if st.st_uid != os.geteuid():
        raise TlsError(f"the state directory {state_dir} belongs to another user: use a directory of your own")


def _write_atomic(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and a rename;
    the file has ``mode`` from its creation on (no window with wider rights)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, mode)
    try:
        os.fchmod(fd, mode)  # the umask may have taken bits away; never added any
        with os.fdopen(fd, "wb", closefd=False) as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    finally:
        os.close(fd)
    try:
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


@contextlib.contextmanager
def _locked(state_dir: Path) -> Iterator[None]:
    """One process at a time makes or renews the files (two dashboards started together)."""
    fd = os.open(state_dir / LOCK, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _make_ca(state_dir: Path, at: dt.datetime,
             names: list[x509.GeneralName]) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    # The host name in the CA's name tells a tablet's certificate list which machine it trusts.
    name = x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, "npts-roll dashboard"),
        x509.NameAttribute(NameOID.COMMON_NAME, f"npts-roll local CA {socket.gethostname()}"[:64]),
    ])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(at - BACKDATE).not_valid_after(at - BACKDATE + CA_VALIDITY)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                     crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ski, critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
        .add_extension(_name_constraints(names), critical=True)
        .sign(key, hashes.SHA256())
    )
    _write_atomic(state_dir / CA_KEY, _key_pem(key), 0o600)
    _write_atomic(state_dir / CA_CERT, _cert_pem(cert), 0o644)
    log.info("made a local CA in %s (SHA-256 %s): install %s on each tablet", state_dir,
             ca_fingerprint(_cert_pem(cert)), state_dir / CA_CERT)
    return cert, key


def _load_ca(state_dir: Path, at: dt.datetime) -> tuple[x509.Certificate, CertificateIssuerPrivateKeyTypes] | None:
    cert_path, key_path = state_dir / CA_CERT, state_dir / CA_KEY
    if not cert_path.exists() and not key_path.exists():
        return None
    if not cert_path.exists() or not key_path.exists():
        present, missing = (cert_path, key_path) if cert_path.exists() else (key_path, cert_path)
        raise TlsError(f"{present} is there but {missing} is not: restore it, or remove {present} to make a new CA "
                       "(every tablet must then install the new one)")
    _check_private(key_path)
    cert = _load_certs(_read(cert_path, "the local CA"), cert_path, "the local CA")[0]
    key = _load_key(_read(key_path, "the local CA's key"), key_path, "the local CA's key")
    if not _key_matches(key, cert):
        raise TlsError(f"{key_path} is not the key of {cert_path}: restore the pair, or remove both to make a new CA "
                       "(every tablet must then install the new one)")
    if at >= cert.not_valid_after_utc - RENEW_BEFORE:
        log.warning("the local CA %s ends on %s: making a new one; every tablet must install it again",
                    cert_path, f"{cert.not_valid_after_utc:%Y-%m-%d}")
        return None
    return cert, key


def _server_reusable(state_dir: Path, ca: x509.Certificate, wanted: list[x509.GeneralName], at: dt.datetime) -> bool:
    cert_path, key_path = state_dir / SERVER_CERT, state_dir / SERVER_KEY
    if not cert_path.exists() or not key_path.exists():
        return False
    _check_private(key_path)
    try:
        cert = x509.load_pem_x509_certificates(cert_path.read_bytes())[0]
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature, OSError, UnsupportedAlgorithm) as exc:
        log.info("reissuing the server certificate in %s: the old one is unusable (%s)", state_dir, exc)
        return False
    if not isinstance(key, ec.EllipticCurvePrivateKey) or not _key_matches(key, cert):
        log.info("reissuing the server certificate in %s: its key does not match", state_dir)
        return False
    missing = [str(n.value) for n in wanted if n not in _names_of(cert)]
    if missing:
        log.info("reissuing the server certificate in %s: it does not cover %s", state_dir, ", ".join(missing))
        return False
    if not cert.not_valid_before_utc <= at < cert.not_valid_after_utc - RENEW_BEFORE:
        log.info("reissuing the server certificate in %s: it ends on %s", state_dir,
                 f"{cert.not_valid_after_utc:%Y-%m-%d}")
        return False
    return True


def _issue_server(state_dir: Path, ca: x509.Certificate, ca_key: CertificateIssuerPrivateKeyTypes,
                  names: list[x509.GeneralName], at: dt.datetime) -> None:
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, "npts-roll dashboard"),
        # Not a host name: the names are in subjectAltName alone, and a common name that looks like
        # one (an address) would be held to the CA's DNS name constraints by OpenSSL and fail.
        x509.NameAttribute(NameOID.COMMON_NAME, "npts-roll dashboard server"),
    ])
    ca_ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    not_before = max(at - BACKDATE, ca.not_valid_before_utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject).issuer_name(ca.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(min(not_before + SERVER_VALIDITY, ca.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                     crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    # Key first: a crash between the two leaves a key that matches no certificate, which the next
    # start sees (_server_reusable) and reissues.
    _write_atomic(state_dir / SERVER_KEY, _key_pem(key), 0o600)
    _write_atomic(state_dir / SERVER_CERT, _cert_pem(cert), 0o644)
    log.info("issued a server certificate in %s for %s, valid to %s", state_dir,
             ", ".join(str(n.value) for n in names), f"{cert.not_valid_after_utc:%Y-%m-%d}")


def local_tls(state_dir: Path, hosts: Sequence[str], *, now: dt.datetime | None = None) -> TlsMaterial:
    """The local CA of ``state_dir`` (made on first use) and a server certificate it signs for
    exactly ``hosts`` (names and addresses, e.g. :func:`served_addresses`).

    The server certificate is reused while it covers every host and is more than
    :data:`RENEW_BEFORE` from its end, so a restart changes nothing a tablet sees; otherwise a new
    one is issued under the same CA, which tablets already trust. ``now`` (UTC) is for tests.
    """
    state_dir = Path(state_dir)
    at = _utc(now)
    wanted = _normal_hosts(hosts)
    _prepare_dir(state_dir)
    try:
        with _locked(state_dir):
            loaded = _load_ca(state_dir, at)
            ca, ca_key = loaded if loaded is not None else _make_ca(state_dir, at, wanted)
            _check_ca_reach(ca, wanted, state_dir)
            if loaded is None or not _server_reusable(state_dir, ca, wanted, at):
                _issue_server(state_dir, ca, ca_key, wanted, at)
    except OSError as exc:
        raise TlsError(f"cannot write the certificates in {state_dir}: {exc.strerror}") from None
    server = x509.load_pem_x509_certificates((state_dir / SERVER_CERT).read_bytes())[0]
    return TlsMaterial(cert_path=state_dir / SERVER_CERT, key_path=state_dir / SERVER_KEY,
                       ca_cert_path=state_dir / CA_CERT, ca_fingerprint_sha256=ca_fingerprint(_cert_pem(ca)),
                       generated=True, not_after=server.not_valid_after_utc)


# -- serving --------------------------------------------------------------------------------


def server_ssl_context(material: TlsMaterial) -> ssl.SSLContext:
    """A server-side context with ``material``'s certificate chain, TLS 1.2 and later only."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(certfile=material.cert_path, keyfile=material.key_path)
    except (ssl.SSLError, OSError) as exc:
        raise TlsError(f"TLS cannot use {material.cert_path} with {material.key_path}: {exc}") from None
    return ctx


#: Linux ioctl that reads an interface's IPv4 address (<linux/sockios.h>).
_SIOCGIFADDR: Final = 0x8915


def _interface_ipv4() -> list[str]:
    """IPv4 addresses of this machine's interfaces (Linux: SIOCGIFADDR per interface; none elsewhere)."""
    out: list[str] = []
    with contextlib.suppress(OSError), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _, name in socket.if_nameindex():
            try:
                # struct ifreq: a 16-byte name, then a sockaddr_in whose address is at offset 20.
                ifreq = fcntl.ioctl(s.fileno(), _SIOCGIFADDR, struct.pack("256s", name.encode()[:15]))
            except OSError:
                continue  # an interface without an IPv4 address
            out.append(socket.inet_ntoa(ifreq[20:24]))
    return out


def _interface_ipv6() -> list[str]:
    """Global and unique-local IPv6 addresses of this machine's interfaces (Linux /proc/net/if_inet6);
    link-local ones are left out: a browser cannot open a URL with one (it needs a zone)."""
    out: list[str] = []
    with contextlib.suppress(OSError), open("/proc/net/if_inet6") as f:
        for line in f:
            hexaddr = line.split()[0]
            addr = ipaddress.IPv6Address(bytes.fromhex(hexaddr))
            if not addr.is_link_local:
                out.append(str(addr))
    return out


def _resolve(name: str) -> list[str]:
    try:
        infos = socket.getaddrinfo(name, None, proto=socket.IPPROTO_TCP)
    except (OSError, UnicodeError):
        return []
    return [str(ipaddress.ip_address(str(info[4][0]).split("%", 1)[0])) for info in infos]


def served_addresses(host: str) -> list[str]:
    """The names and addresses a client may use to reach a server bound to ``host``.

    For ``0.0.0.0`` (every IPv4 interface): this machine's host name, ``<host name>.local`` (mDNS),
    ``localhost`` and every IPv4 address of its interfaces; for ``::`` (every interface, both
    families on Linux) the IPv6 addresses too (not link-local). For one address: that address,
    ``localhost`` for a loopback one, and this machine's name when the name resolves to it. For a
    name: the name and the addresses it resolves to. Names come first, then addresses, each once.
    No packet is sent: the addresses come from the interfaces and the host name resolver.
    """
    host = host.strip().strip("[]")
    hostname = socket.gethostname().lower()
    names: list[str] = []
    addrs: list[str] = []
    try:
        ip: ipaddress.IPv4Address | ipaddress.IPv6Address | None = ipaddress.ip_address(host)
    except ValueError:
        ip = None
    if ip is not None and ip.is_unspecified:
        want_v6 = ip.version == 6
        # mDNS answers for the first label only (RFC 6762): "node" and "node.example.org" both as "node.local".
        names = [hostname, f"{hostname.split('.')[0]}.local", "localhost"] if hostname else ["localhost"]
        addrs = ["127.0.0.1", *_interface_ipv4(), *[a for a in _resolve(hostname) if ":" not in a]]
        if want_v6:
            addrs += ["::1", *_interface_ipv6(), *[a for a in _resolve(hostname) if ":" in a]]
    elif ip is not None:
        addrs = [str(ip)]
        if ip.is_loopback:
            names.append("localhost")
        if hostname and str(ip) in _resolve(hostname):
            names.append(hostname)
    else:
        names = [host.lower()]
        addrs = _resolve(host)
    out: list[str] = []
    for item in names + addrs:
        if item and item not in out:
            out.append(item)
    return out
