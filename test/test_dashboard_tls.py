"""The dashboard's TLS material: the local CA and its server certificate, a site's own pair, and
the TLS context, checked with cryptography and with real handshakes over 127.0.0.1."""

from __future__ import annotations

import datetime as dt
import hashlib
import http.server
import ipaddress
import os
import shutil
import socket
import ssl
import stat
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from dashboard_messages import CHROMIUM, CHROMIUM_ARGS, require_chromium

from npts_roll.dashboard.tls import (
    TlsError,
    ca_fingerprint,
    certificate_hosts,
    local_tls,
    served_addresses,
    server_ssl_context,
    site_tls,
)

HOSTS = ["vm-test", "localhost", "127.0.0.1", "192.0.2.7", "::1"]


@pytest.fixture
def open_umask() -> Iterator[None]:
    """umask 0: the modes below are the code's own, not the umask's."""
    old = os.umask(0)
    try:
        yield
    finally:
        os.umask(old)


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _mode(path: Path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def _sans(cert: x509.Certificate) -> tuple[set[str], set[str]]:
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return set(san.get_values_for_type(x509.DNSName)), {str(a) for a in san.get_values_for_type(x509.IPAddress)}


def test_the_local_ca_signs_a_server_certificate_for_exactly_the_hosts(tmp_path: Path) -> None:
    m = local_tls(tmp_path / "state", HOSTS)
    assert m.generated and m.ca_cert_path == tmp_path / "state" / "ca.pem"
    ca, server = _cert(m.ca_cert_path), _cert(m.cert_path)

    assert _sans(server) == ({"vm-test", "localhost"}, {"127.0.0.1", "192.0.2.7", "::1"})
    server.verify_directly_issued_by(ca)  # raises when the CA did not sign it
    assert server.issuer == ca.subject

    bc = server.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical and not bc.value.ca
    ku = server.extensions.get_extension_for_class(x509.KeyUsage)
    assert ku.critical and ku.value.digital_signature and not ku.value.key_cert_sign
    assert list(server.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [ExtendedKeyUsageOID.SERVER_AUTH]
    ca_ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    aki = server.extensions.get_extension_for_class(x509.AuthorityKeyIdentifier).value
    assert aki.key_identifier == ca_ski.digest
    assert server.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value.digest != ca_ski.digest

    ca_bc = ca.extensions.get_extension_for_class(x509.BasicConstraints)
    assert ca_bc.critical and ca_bc.value.ca
    ca_ku = ca.extensions.get_extension_for_class(x509.KeyUsage).value
    assert ca_ku.key_cert_sign and ca_ku.crl_sign
    assert ca.subject == ca.issuer

    # Browsers: a server certificate of at most 398 days (CA/B BR 6.3.2); the CA about ten years.
    assert server.not_valid_after_utc - server.not_valid_before_utc <= dt.timedelta(days=397)
    assert server.not_valid_after_utc - server.not_valid_before_utc >= dt.timedelta(days=390)
    assert dt.timedelta(days=3600) <= ca.not_valid_after_utc - ca.not_valid_before_utc <= dt.timedelta(days=3660)
    assert m.not_after == server.not_valid_after_utc
    assert isinstance(server.public_key(), ec.EllipticCurvePublicKey)
    assert isinstance(server.signature_hash_algorithm, hashes.SHA256)


def test_the_fingerprint_is_sha256_of_the_der_in_colon_hex(tmp_path: Path) -> None:
    m = local_tls(tmp_path / "state", ["localhost"])
    assert m.ca_cert_path is not None
    pem = m.ca_cert_path.read_text()
    digest = hashlib.sha256(ssl.PEM_cert_to_DER_cert(pem)).hexdigest().upper()
    expected = ":".join(digest[i:i + 2] for i in range(0, 64, 2))
    assert m.ca_fingerprint_sha256 == expected == ca_fingerprint(pem) == ca_fingerprint(pem.encode())
    assert len(expected) == 95
    if shutil.which("openssl"):  # the form an operator compares with on the console
        out = subprocess.run(["openssl", "x509", "-noout", "-fingerprint", "-sha256", "-in", str(m.ca_cert_path)],
                             capture_output=True, text=True, check=True).stdout
        assert out.strip().split("=", 1)[1] == expected


@contextmanager
def _tls_server(ctx: ssl.SSLContext) -> Iterator[tuple[int, list[BaseException]]]:
    """A TLS server on 127.0.0.1 that answers each handshake with b"ok"; server-side errors are collected."""
    errors: list[BaseException] = []
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(10.0)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            with conn:
                conn.settimeout(10.0)
                try:
                    with ctx.wrap_socket(conn, server_side=True) as tls_conn:
                        tls_conn.sendall(b"ok")
                        tls_conn.recv(1)
                except (ssl.SSLError, OSError) as exc:
                    errors.append(exc)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield listener.getsockname()[1], errors
    finally:
        stop.set()
        listener.close()
        thread.join(timeout=10.0)


def _handshake(port: int, client: ssl.SSLContext, server_hostname: str) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10.0) as raw, \
            client.wrap_socket(raw, server_hostname=server_hostname) as conn:
        data = conn.recv(2)
        assert conn.version() in ("TLSv1.2", "TLSv1.3")
        return data


def test_a_client_that_trusts_only_the_ca_completes_a_handshake(tmp_path: Path) -> None:
    m = local_tls(tmp_path / "state", HOSTS)
    other = local_tls(tmp_path / "other", HOSTS)  # an independent CA: a new key and name
    assert other.ca_fingerprint_sha256 != m.ca_fingerprint_sha256
    ctx = server_ssl_context(m)
    assert ctx.minimum_version == ssl.TLSVersion.TLSv1_2

    trusting = ssl.create_default_context(cafile=str(m.ca_cert_path))
    trusting_other = ssl.create_default_context(cafile=str(other.ca_cert_path))
    with _tls_server(ctx) as (port, _):
        for name in ("localhost", "vm-test", "127.0.0.1", "192.0.2.7"):
            assert _handshake(port, trusting, name) == b"ok"
        with pytest.raises(ssl.SSLCertVerificationError, match="certificate verify failed"):
            _handshake(port, trusting_other, "localhost")
        with pytest.raises(ssl.SSLCertVerificationError, match=r"match|mismatch"):
            _handshake(port, trusting, "elsewhere.example")
        with pytest.raises(ssl.SSLCertVerificationError, match=r"match|mismatch"):
            _handshake(port, trusting, "192.0.2.8")
        # The system's CAs alone do not know the local one.
        with pytest.raises(ssl.SSLCertVerificationError):
            _handshake(port, ssl.create_default_context(), "localhost")


def test_files_and_directory_are_private_whatever_the_umask(tmp_path: Path, open_umask: None) -> None:
    state = tmp_path / "deep" / "state"
    m = local_tls(state, ["localhost"])
    assert _mode(state) == 0o700
    assert _mode(state / "ca-key.pem") == 0o600
    assert _mode(m.key_path) == 0o600
    assert _mode(m.cert_path) == 0o644 and _mode(state / "ca.pem") == 0o644
    assert not [p.name for p in state.iterdir() if p.name.endswith(".tmp")]
    # The keys are what they say: unencrypted PKCS#8 P-256, the pair of each certificate.
    key = serialization.load_pem_private_key(m.key_path.read_bytes(), password=None)
    assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
    assert key.public_key() == _cert(m.cert_path).public_key()


def test_the_same_files_are_used_again_across_restarts(tmp_path: Path) -> None:
    state = tmp_path / "state"
    first = local_tls(state, HOSTS)
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in state.glob("*.pem")}
    again = local_tls(state, list(reversed(HOSTS)))  # the same hosts in another order
    assert again == first
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in state.glob("*.pem")} == before
    # Fewer hosts are still covered: the certificate a tablet saw stays.
    assert local_tls(state, ["localhost"]).cert_path.read_bytes() == before["server.pem"][0]


def test_dashboards_started_together_make_one_ca(tmp_path: Path) -> None:
    """Four processes at once on a fresh state directory: one CA, one server certificate, all four
    report the same (the lock in the state directory)."""
    state = tmp_path / "state"
    code = ("import sys; from pathlib import Path; from npts_roll.dashboard.tls import local_tls; "
            "m = local_tls(Path(sys.argv[1]), ['localhost', '127.0.0.1']); print(m.ca_fingerprint_sha256)")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(state)], stdout=subprocess.PIPE, text=True)
             for _ in range(4)]
    outs = [p.communicate(timeout=120)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0] * 4
    assert len(set(outs)) == 1 and outs[0] == ca_fingerprint((state / "ca.pem").read_bytes())
    _cert(state / "server.pem").verify_directly_issued_by(_cert(state / "ca.pem"))


def test_a_new_host_gets_a_new_server_certificate_under_the_same_ca(tmp_path: Path) -> None:
    state = tmp_path / "state"
    first = local_tls(state, HOSTS)
    ca_before = (state / "ca.pem").read_bytes()
    server_before = first.cert_path.read_bytes()
    second = local_tls(state, [*HOSTS, "10.1.2.3", "tablet-link.local"])
    assert (state / "ca.pem").read_bytes() == ca_before
    assert second.ca_fingerprint_sha256 == first.ca_fingerprint_sha256
    assert second.cert_path.read_bytes() != server_before
    dns, ips = _sans(_cert(second.cert_path))
    assert dns == {"vm-test", "localhost", "tablet-link.local"}
    assert ips == {"127.0.0.1", "192.0.2.7", "::1", "10.1.2.3"}
    _cert(second.cert_path).verify_directly_issued_by(_cert(state / "ca.pem"))


def test_a_certificate_near_its_end_is_reissued(tmp_path: Path) -> None:
    state = tmp_path / "state"
    t0 = dt.datetime(2027, 1, 10, 12, 0, tzinfo=dt.UTC)
    first = local_tls(state, HOSTS, now=t0)
    assert first.not_after == t0 - dt.timedelta(minutes=5) + dt.timedelta(days=397)
    ca_before = (state / "ca.pem").read_bytes()
    # 300 days on: more than 30 days left, the same certificate.
    assert local_tls(state, HOSTS, now=t0 + dt.timedelta(days=300)) == first
    # 370 days on: 27 days left, a new one from then on, same CA.
    later = t0 + dt.timedelta(days=370)
    renewed = local_tls(state, HOSTS, now=later)
    assert renewed.not_after == later - dt.timedelta(minutes=5) + dt.timedelta(days=397)
    assert (state / "ca.pem").read_bytes() == ca_before
    # Long past the end: reissued too (a machine left in a drawer for two years).
    assert local_tls(state, HOSTS, now=t0 + dt.timedelta(days=800)).not_after > t0 + dt.timedelta(days=800)
    # A CA at its end is replaced, and the tablets are told (a warning) to install the new one.
    past_ca = t0 + dt.timedelta(days=3650 - 10)
    assert local_tls(state, HOSTS, now=past_ca).ca_fingerprint_sha256 != first.ca_fingerprint_sha256


def test_a_naive_now_is_taken_as_utc(tmp_path: Path) -> None:
    m = local_tls(tmp_path / "s", ["localhost"], now=dt.datetime(2030, 5, 1, 8, 0))
    assert m.not_after == dt.datetime(2030, 5, 1, 7, 55, tzinfo=dt.UTC) + dt.timedelta(days=397)


def test_loosened_state_is_refused_with_the_fix(tmp_path: Path) -> None:
    state = tmp_path / "state"
    local_tls(state, ["localhost"])
    (state / "ca-key.pem").chmod(0o644)
    with pytest.raises(TlsError, match=f"chmod 600 {state / 'ca-key.pem'}"):
        local_tls(state, ["localhost"])
    (state / "ca-key.pem").chmod(0o600)
    (state / "server-key.pem").chmod(0o640)
    with pytest.raises(TlsError, match="chmod 600"):
        local_tls(state, ["localhost"])
    (state / "server-key.pem").chmod(0o600)
    state.chmod(0o777)
    with pytest.raises(TlsError, match=f"chmod 700 {state}"):
        local_tls(state, ["localhost"])
    state.chmod(0o700)
    local_tls(state, ["localhost"])


def test_a_ca_without_its_key_is_not_replaced_silently(tmp_path: Path) -> None:
    state = tmp_path / "state"
    local_tls(state, ["localhost"])
    (state / "ca-key.pem").unlink()
    with pytest.raises(TlsError, match=r"ca-key\.pem is not.*remove .*ca\.pem to make a new CA"):
        local_tls(state, ["localhost"])
    (state / "ca.pem").write_text("garbage\n")
    (state / "ca-key.pem").write_bytes(b"")
    (state / "ca-key.pem").chmod(0o600)
    with pytest.raises(TlsError, match="not a PEM certificate"):
        local_tls(state, ["localhost"])


def test_a_damaged_server_certificate_is_reissued(tmp_path: Path) -> None:
    state = tmp_path / "state"
    first = local_tls(state, ["localhost"])
    first.cert_path.write_text("-----BEGIN CERTIFICATE-----\nbroken\n-----END CERTIFICATE-----\n")
    again = local_tls(state, ["localhost"])
    _cert(again.cert_path).verify_directly_issued_by(_cert(state / "ca.pem"))
    # A key left by a crash between the two writes (it matches no certificate): reissued as well.
    other = ec.generate_private_key(ec.SECP256R1())
    again.key_path.write_bytes(other.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                   serialization.NoEncryption()))
    third = local_tls(state, ["localhost"])
    key = serialization.load_pem_private_key(third.key_path.read_bytes(), password=None)
    assert key.public_key() == _cert(third.cert_path).public_key()
    server_ssl_context(third)


def test_hosts_that_are_not_hosts_are_refused(tmp_path: Path) -> None:
    with pytest.raises(TlsError, match="at least one"):
        local_tls(tmp_path / "s", [])
    with pytest.raises(TlsError, match="neither a host name nor an IP address"):
        local_tls(tmp_path / "s", ["http://x/"])
    # Brackets and a zone are what a URL or an interface listing gives: taken as the address.
    m = local_tls(tmp_path / "s", ["[::1]", "fe80::1%eth0", "LocalHost."])
    assert _sans(_cert(m.cert_path)) == ({"localhost"}, {"::1", "fe80::1"})


def _https_server(ctx: ssl.SSLContext) -> tuple[http.server.ThreadingHTTPServer, int]:
    class Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            body = b"<title>dashboard-ok</title>"
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Page)
    httpd.socket = ctx.wrap_socket(httpd.socket, server_side=True)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd, httpd.server_address[1]


def _chromium_visits(home: Path, urls: list[str]) -> list[str]:
    """The title of each page, or Chromium's network error, in a browser whose certificate store
    is the NSS database of ``home`` (Chromium on Linux trusts what ``~/.pki/nssdb`` holds)."""
    from playwright.sync_api import Error, sync_playwright

    out = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, env={**os.environ, "HOME": str(home)},
                                    args=[*CHROMIUM_ARGS, "--host-resolver-rules=MAP other.example 127.0.0.1"])
        try:
            page = browser.new_page()
            for url in urls:
                try:
                    page.goto(url, timeout=20_000)
                    out.append(page.title())
                except Error as exc:
                    out.append(str(exc).splitlines()[0].split(" at ")[0].removeprefix("Page.goto: "))
        finally:
            browser.close()
    return out


def test_chromium_trusts_the_certificate_through_the_local_ca_alone(tmp_path: Path) -> None:
    """The browser's own verdict on what is made here: with the CA installed (as a tablet would),
    by name and by address; without it, or for a name not in the certificate, refused."""
    require_chromium()
    certutil = shutil.which("certutil")
    if certutil is None:
        pytest.skip("no certutil to install the CA for Chromium (Debian: apt-get install libnss3-tools)")
    m = local_tls(tmp_path / "state", ["localhost", "127.0.0.1"])
    trusting, plain = tmp_path / "tablet", tmp_path / "stranger"
    (trusting / ".pki" / "nssdb").mkdir(parents=True)
    plain.mkdir()
    db = f"sql:{trusting / '.pki' / 'nssdb'}"
    subprocess.run([certutil, "-N", "-d", db, "--empty-password"], check=True)
    subprocess.run([certutil, "-A", "-d", db, "-t", "C,,", "-n", "npts-roll local CA", "-i", str(m.ca_cert_path)],
                   check=True)
    httpd, port = _https_server(server_ssl_context(m))
    try:
        assert _chromium_visits(trusting, [f"https://localhost:{port}/", f"https://127.0.0.1:{port}/",
                                           f"https://other.example:{port}/"]) == \
            ["dashboard-ok", "dashboard-ok", "net::ERR_CERT_COMMON_NAME_INVALID"]
        assert _chromium_visits(plain, [f"https://localhost:{port}/"]) == ["net::ERR_CERT_AUTHORITY_INVALID"]
    finally:
        httpd.shutdown()
        httpd.server_close()


# -- a site's own certificate ---------------------------------------------------------------


def _site_pair(tmp_path: Path, *, days: tuple[int, int] = (-1, 90), name: str = "site") -> tuple[Path, Path]:
    """A certificate and key such as a site's CA would hand out, made here by hand."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "dash.site.example")])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now + dt.timedelta(days=days[0])).not_valid_after(now + dt.timedelta(days=days[1]))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("dash.site.example"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
            .sign(key, hashes.SHA256()))
    cert_path, key_path = tmp_path / f"{name}.crt", tmp_path / f"{name}.key"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.TraditionalOpenSSL,
                                           serialization.NoEncryption()))
    key_path.chmod(0o600)
    return cert_path, key_path


def test_a_site_pair_is_served(tmp_path: Path) -> None:
    cert, key = _site_pair(tmp_path)
    m = site_tls(cert, key)
    assert (m.cert_path, m.key_path, m.ca_cert_path, m.ca_fingerprint_sha256, m.generated) == (cert, key, None, None, False)
    assert m.not_after == _cert(cert).not_valid_after_utc
    assert certificate_hosts(cert) == ["dash.site.example", "127.0.0.1"]  # what the Host allow-list may add
    client = ssl.create_default_context(cafile=str(cert))  # self-signed: it is its own CA here
    with _tls_server(server_ssl_context(m)) as (port, _):
        assert _handshake(port, client, "dash.site.example") == b"ok"


def test_a_site_pair_that_does_not_match_is_refused(tmp_path: Path) -> None:
    cert, _ = _site_pair(tmp_path, name="a")
    _, other_key = _site_pair(tmp_path, name="b")
    with pytest.raises(TlsError, match=f"the TLS key {other_key} is not the key of the certificate {cert}"):
        site_tls(cert, other_key)


def test_an_expired_or_future_site_certificate_is_refused(tmp_path: Path) -> None:
    cert, key = _site_pair(tmp_path, days=(-400, -2))
    with pytest.raises(TlsError, match="expired on"):
        site_tls(cert, key)
    cert, key = _site_pair(tmp_path, days=(3, 90))
    with pytest.raises(TlsError, match=r"valid only from.*clock"):
        site_tls(cert, key)
    # The same pair is fine once its time has come (now is an argument for this).
    site_tls(cert, key, now=dt.datetime.now(dt.UTC) + dt.timedelta(days=4))


def test_unreadable_site_files_say_what_is_wrong(tmp_path: Path) -> None:
    cert, key = _site_pair(tmp_path)
    with pytest.raises(TlsError, match="does not exist"):
        site_tls(tmp_path / "nope.crt", key)
    with pytest.raises(TlsError, match="is not a PEM certificate"):
        site_tls(key, key)
    with pytest.raises(TlsError, match="is not a PEM private key"):
        site_tls(cert, cert)
    with pytest.raises(TlsError, match="is a directory"):
        site_tls(cert, tmp_path)
    encrypted = tmp_path / "enc.key"
    private = serialization.load_pem_private_key(key.read_bytes(), password=None)
    encrypted.write_bytes(private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                serialization.BestAvailableEncryption(b"secret")))
    with pytest.raises(TlsError, match="encrypted"):
        site_tls(cert, encrypted)


# -- the addresses served -------------------------------------------------------------------


def test_served_addresses_of_one_address() -> None:
    assert served_addresses("127.0.0.1")[:1] == ["localhost"]
    assert set(served_addresses("127.0.0.1")) >= {"localhost", "127.0.0.1"}
    assert "::1" in served_addresses("::1")
    # An address of no interface here: itself, and no loopback name.
    assert served_addresses("192.0.2.200")[-1] == "192.0.2.200" and "localhost" not in served_addresses("192.0.2.200")
    assert served_addresses("localhost")[0] == "localhost" and "127.0.0.1" in served_addresses("localhost")


def _ip_addr(family: str) -> set[str]:
    out = subprocess.run(["ip", "-o", family, "addr", "show"], capture_output=True, text=True, check=True).stdout
    return {line.split()[3].split("/")[0] for line in out.splitlines() if " scope link " not in line}


def test_served_addresses_of_every_interface() -> None:
    hostname = socket.gethostname().lower()
    v4 = served_addresses("0.0.0.0")
    assert v4[:3] == [hostname, f"{hostname.split('.')[0]}.local", "localhost"]
    assert "127.0.0.1" in v4
    assert not [a for a in v4 if ":" in a], "0.0.0.0 serves IPv4 only"
    both = served_addresses("::")
    assert set(v4) <= set(both) and "::1" in both
    assert len(both) == len(set(both))
    if shutil.which("ip"):  # the interfaces as iproute2 lists them, independently of the ioctl
        assert _ip_addr("-4") <= set(v4)
        assert _ip_addr("-6") <= set(both)
    for a in v4[3:]:
        ipaddress.ip_address(a)  # raises on anything but an address


def test_a_certificate_for_the_served_addresses_is_accepted_on_loopback(tmp_path: Path) -> None:
    m = local_tls(tmp_path / "state", served_addresses("0.0.0.0"))
    client = ssl.create_default_context(cafile=str(m.ca_cert_path))
    with _tls_server(server_ssl_context(m)) as (port, _):
        for name in ("localhost", "127.0.0.1", socket.gethostname()):
            assert _handshake(port, client, name) == b"ok"


def _signed_by_the_ca(m: object, tmp_path: Path, name: str) -> ssl.SSLContext:
    """A server context with a certificate for ``name`` that the local CA's key signs, as whoever
    took the key from the state directory would make one."""
    state = Path(m.ca_cert_path).parent  # type: ignore[attr-defined]
    ca = _cert(state / "ca.pem")
    ca_key = serialization.load_pem_private_key((state / "ca-key.pem").read_bytes(), password=None)
    key = ec.generate_private_key(ec.SECP256R1())
    try:
        san: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        san = x509.DNSName(name)
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "rogue server")]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=30))
            .add_extension(x509.SubjectAlternativeName([san]), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))  # type: ignore[arg-type]
    cert_path, key_path = tmp_path / f"rogue-{name}.pem", tmp_path / f"rogue-{name}-key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(cert_path, key_path)
    return ctx


def test_the_local_ca_vouches_for_local_names_and_the_addresses_served_only(tmp_path: Path) -> None:
    m = local_tls(tmp_path / "state", HOSTS)
    assert m.ca_cert_path is not None
    constraints = _cert(m.ca_cert_path).extensions.get_extension_for_class(x509.NameConstraints)
    assert constraints.critical  # a client that does not know the extension must refuse the CA, not ignore it
    trusting = ssl.create_default_context(cafile=str(m.ca_cert_path))
    # OpenSSL, as the client, enforces the constraints (RFC 5280 sec. 4.2.1.10) on any chain.
    for name, vouched in (("localhost", True), ("tablet-link.local", True), ("10.42.0.1", True), ("vm-test", True),
                          ("192.0.2.7", True), ("evil.example", False), ("vm-test.evil.example", False),
                          ("8.8.8.8", False), ("192.0.2.8", False)):
        with _tls_server(_signed_by_the_ca(m, tmp_path, name)) as (port, _):
            if vouched:
                assert _handshake(port, trusting, name) == b"ok", name
            else:
                with pytest.raises(ssl.SSLCertVerificationError, match="certificate verify failed"):
                    _handshake(port, trusting, name)
    # A name served later that the CA may not vouch for: said, with the ways out.
    assert local_tls(tmp_path / "state", [*HOSTS, "10.1.2.3", "tablet.local"]).ca_fingerprint_sha256 == \
        m.ca_fingerprint_sha256
    with pytest.raises(TlsError, match=r"may vouch only .* site\.example .*--tls-cert"):
        local_tls(tmp_path / "state", [*HOSTS, "site.example"])
