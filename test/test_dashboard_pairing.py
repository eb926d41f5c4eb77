"""Pairing: token files, constant-time token checks with rate limits, sessions, cookies, the
pairing URL and its QR code (decoded back with zxing-cpp, as a tablet's camera would)."""

from __future__ import annotations

import base64
import logging
import os
import stat
from collections.abc import Iterator
from http.cookies import SimpleCookie
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
import segno
import zxingcpp

from npts_roll.dashboard.pairing import (
    COOKIE_PLAIN,
    COOKIE_SECURE,
    Outcome,
    Pairing,
    PairingError,
    ensure_token_file,
    new_token,
    pairing_url,
    peer_key,
    presented_token,
    qr_terminal,
    read_token_file,
    session_from_cookies,
    write_token_file,
)

TOKEN = "kq3T0vS9fP1xWm8aZr2LcY7dHn4JbE6uGi5oQs0tVwA"  # 43 characters, as new_token() makes them


class Clock:
    """A clock the test moves by hand [s]."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def open_umask() -> Iterator[None]:
    old = os.umask(0)
    try:
        yield
    finally:
        os.umask(old)


def test_new_tokens_are_random_url_safe_and_at_least_128_bits() -> None:
    tokens = {new_token() for _ in range(50)}
    assert len(tokens) == 50
    for t in tokens:
        raw = base64.urlsafe_b64decode(t + "=" * (-len(t) % 4))
        assert len(raw) * 8 >= 128
        assert set(t) <= set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_")


# -- token files ----------------------------------------------------------------------------


def test_a_token_file_is_written_0600_and_read_back(tmp_path: Path, open_umask: None) -> None:
    path = tmp_path / "secrets" / "dashboard.token"
    write_token_file(path, TOKEN)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(path.parent).st_mode) == 0o700
    assert path.read_text() == TOKEN + "\n"
    assert read_token_file(path) == TOKEN
    assert not list(path.parent.glob(".*.tmp"))
    # Written again (a rotation): still 0600, the new token.
    other = new_token()
    write_token_file(path, other)
    assert read_token_file(path) == other and stat.S_IMODE(os.stat(path).st_mode) == 0o600


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620, 0o602, 0o660])
def test_a_token_file_others_can_read_or_write_is_refused(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "dashboard.token"
    path.write_text(TOKEN + "\n")
    path.chmod(mode)
    with pytest.raises(PairingError, match=f"chmod 600 {path}$"):
        read_token_file(path)
    path.chmod(0o600)
    assert read_token_file(path) == TOKEN
    path.chmod(0o400)  # read-only for its owner is fine
    assert read_token_file(path) == TOKEN


@pytest.mark.parametrize(("content", "message"), [
    ("", "is empty"),
    ("\n  \n", "is empty"),
    ("short-token\n", "at least 22"),
    ("has spaces inside it and is long enough\n", "characters a URL would have to escape"),
    ("pässwört-pässwört-pässwört\n", "not ASCII"),
])
def test_a_token_file_with_no_usable_token_is_refused(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "dashboard.token"
    path.write_bytes(content.encode())
    path.chmod(0o600)
    with pytest.raises(PairingError, match=message):
        read_token_file(path)


def test_a_token_file_that_is_not_a_plain_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(PairingError, match="does not exist"):
        read_token_file(tmp_path / "missing")
    real = tmp_path / "real.token"
    write_token_file(real, TOKEN)
    link = tmp_path / "link.token"
    link.symlink_to(real)
    with pytest.raises(PairingError, match="symbolic link"):
        read_token_file(link)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o600)
    with pytest.raises(PairingError, match="not a regular file"):
        read_token_file(fifo)


def test_ensure_token_file_makes_one_once_and_rotates_on_demand(tmp_path: Path) -> None:
    path = tmp_path / "dashboard.token"
    first, made = ensure_token_file(path)
    assert made and read_token_file(path) == first
    assert ensure_token_file(path) == (first, False)
    rotated, made = ensure_token_file(path, rotate=True)
    assert made and rotated != first and read_token_file(path) == rotated


# -- tokens ---------------------------------------------------------------------------------


def test_the_right_token_is_ok_and_near_misses_are_wrong() -> None:
    p = Pairing(TOKEN)
    assert p.check_token(TOKEN, "192.0.2.10").ok
    for wrong in ("", TOKEN[:-1], TOKEN + "x", TOKEN.upper(), TOKEN[:-1] + "B", " " + TOKEN, "x" * 10_000, None):
        verdict = p.check_token(wrong, "192.0.2.11")
        assert verdict.outcome in (Outcome.WRONG, Outcome.RATE_LIMITED) and not verdict.ok
    assert p.wrong_count >= 1


def test_tokens_are_compared_as_digests_of_one_length(monkeypatch: pytest.MonkeyPatch) -> None:
    """What hmac.compare_digest is handed: two SHA-256 digests whatever the presented length, so
    the time taken says nothing about the real token's length or its first characters."""
    import npts_roll.dashboard.pairing as pairing_module

    seen: list[tuple[int, int]] = []
    real = pairing_module.hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        seen.append((len(a), len(b)))
        return real(a, b)

    monkeypatch.setattr(pairing_module.hmac, "compare_digest", spy)
    p = Pairing(TOKEN)
    for presented in ("a" * 22, TOKEN[:30], TOKEN, TOKEN + "-longer-than-the-real-one"):
        p.check_token(presented, "192.0.2.10")
    assert seen == [(32, 32)] * 4


def test_a_hundred_wrong_tokens_hold_the_peer_off_with_back_off_and_the_right_token_still_opens(
        caplog: pytest.LogCaptureFixture) -> None:
    clock = Clock()
    seen: list[tuple[str, Outcome, int]] = []
    p = Pairing(TOKEN, clock=clock, max_failures_per_peer=10, window_s=60.0, hold_off_s=60.0, max_hold_off_s=200.0,
                on_failure=lambda peer, outcome, n: seen.append((peer, outcome, n)))
    caplog.set_level(logging.WARNING, logger="npts_roll.dashboard.pairing")
    verdicts = []
    for i in range(100):
        verdicts.append(p.check_token(f"guess-{i:04d}-aaaaaaaaaaaaaaaaaaaa", "192.0.2.66"))
        clock.t += 0.01
    outcomes = [v.outcome for v in verdicts]
    assert outcomes[:10] == [Outcome.WRONG] * 10
    assert outcomes[10:] == [Outcome.RATE_LIMITED] * 90
    # Held off for 60 s from the tenth wrong token (at t = 0.09 s), told on the last one at 0.99 s.
    assert verdicts[-1].retry_after_s == pytest.approx(60.0 - 0.9)
    # The right token is let in, from the held-off peer too: nothing a stranger sharing its
    # address (or its IPv6 /64) does locks a tablet out.
    assert p.check_token(TOKEN, "192.0.2.66").ok
    assert p.check_token(TOKEN, "192.0.2.67").ok
    # Back-off: ten more wrong ones after the hold-off hold the peer off twice as long, then 200 s (the cap).
    for hold in (120.0, 200.0, 200.0):
        clock.t += 1000.0
        for _ in range(10):
            last = p.check_token("guess-again-aaaaaaaaaaaaaaaaaaaa", "192.0.2.66")
        assert last.outcome is Outcome.WRONG
        held = p.check_token("guess-again-aaaaaaaaaaaaaaaaaaaa", "192.0.2.66")
        assert held.outcome is Outcome.RATE_LIMITED and held.retry_after_s == pytest.approx(hold)

    # Each wrong token logged with the peer's address; each hold-off once, not 90 times.
    lines = [r.getMessage() for r in caplog.records]
    assert sum("wrong pairing token from 192.0.2.66" in m for m in lines) == 40
    assert sum("held off" in m and "192.0.2.66" in m for m in lines) == 4
    assert [s for s in seen if s[1] is Outcome.WRONG][:10] == [("192.0.2.66", Outcome.WRONG, n) for n in range(1, 11)]
    assert p.wrong_count == 40 and p.rate_limited_count == 93


def test_a_guesser_with_many_addresses_refuses_no_one_the_right_token() -> None:
    clock = Clock()
    p = Pairing(TOKEN, clock=clock, max_failures_per_peer=5, window_s=30.0)
    tablet = p.open_session()
    for i in range(2000):  # rotating addresses, wrong tokens as fast as they come
        assert p.check_token("wrong-wrong-wrong-wrong-wrong", f"198.51.{i // 256}.{i % 256}").outcome is Outcome.WRONG
    assert p.check_token(TOKEN, "203.0.113.5").ok
    assert p.check_session(tablet)  # the paired tablet keeps its data


def test_an_ipv6_guesser_counts_as_its_64() -> None:
    assert peer_key("2001:db8:1:2::1") == peer_key("2001:db8:1:2:ffff::9") == "2001:db8:1:2::/64"
    assert peer_key("2001:db8:1:3::1") != peer_key("2001:db8:1:2::1")
    assert peer_key("::ffff:192.0.2.1") == "192.0.2.1" == peer_key("192.0.2.1")
    p = Pairing(TOKEN, clock=Clock(), max_failures_per_peer=3)
    for i in range(3):
        p.check_token("wrong-wrong-wrong-wrong-wrong", f"2001:db8:1:2::{i + 1:x}")
    assert p.check_token("wrong-wrong-wrong-wrong-wrong", "2001:db8:1:2::abcd").outcome is Outcome.RATE_LIMITED
    assert p.check_token("wrong-wrong-wrong-wrong-wrong", "2001:db8:1:9::1").outcome is Outcome.WRONG
    assert p.check_token(TOKEN, "2001:db8:1:2::abcd").ok


def test_the_memory_of_peers_is_bounded() -> None:
    p = Pairing(TOKEN, clock=Clock(), max_peers=256)
    for i in range(5000):
        p.check_token("wrong-wrong-wrong-wrong-wrong", f"10.{i // 65536}.{i // 256 % 256}.{i % 256}")
    assert p.peers_remembered == 256
    assert p.wrong_count == 5000


# -- sessions -------------------------------------------------------------------------------


def test_a_session_ends_after_its_ttl() -> None:
    clock = Clock()
    p = Pairing(TOKEN, clock=clock, session_ttl_s=3600.0)
    s = p.open_session()
    assert len(s) >= 43 and s != p.open_session()
    assert p.check_session(s)
    clock.t += 3599.0
    assert p.check_session(s)
    clock.t += 1.0
    assert not p.check_session(s)
    assert not p.check_session(None) and not p.check_session("") and not p.check_session("x" * 10**6)
    assert not p.check_session(TOKEN)  # the token is not a session


def test_rotation_revokes_every_session_and_the_old_token() -> None:
    p = Pairing(TOKEN)
    sessions = [p.open_session() for _ in range(3)]
    assert all(p.check_session(s) for s in sessions)
    new = new_token()
    p.rotate(new)
    assert not any(p.check_session(s) for s in sessions)
    assert p.sessions_open == 0
    assert not p.check_token(TOKEN, "192.0.2.10").ok
    assert p.check_token(new, "192.0.2.10").ok
    with pytest.raises(PairingError, match="at least 22"):
        p.rotate("short")


def test_sessions_are_bounded_in_number_oldest_first() -> None:
    p = Pairing(TOKEN, max_sessions=3)
    s = [p.open_session() for _ in range(5)]
    assert [p.check_session(v) for v in s] == [False, False, True, True, True]
    p.close_session(s[3])
    assert [p.check_session(v) for v in s[2:]] == [True, False, True]


def test_bad_settings_are_refused() -> None:
    with pytest.raises(PairingError, match="session_ttl_s"):
        Pairing(TOKEN, session_ttl_s=0)
    with pytest.raises(PairingError, match="max_failures_per_peer"):
        Pairing(TOKEN, max_failures_per_peer=0)
    with pytest.raises(PairingError, match="at least 22"):
        Pairing("")


# -- cookies --------------------------------------------------------------------------------


def test_the_cookie_has_every_attribute_a_browser_needs() -> None:
    p = Pairing(TOKEN, session_ttl_s=12 * 3600.0)
    value = p.open_session()
    header = p.cookie_header(value)
    assert header == f"__Host-npts_roll_session={value}; Max-Age=43200; Path=/; HttpOnly; Secure; SameSite=Strict"
    # The standard library's cookie parser reads the same attributes back.
    jar: SimpleCookie = SimpleCookie()
    jar.load(header)
    morsel = jar[COOKIE_SECURE]
    assert morsel.value == value
    assert (morsel["max-age"], morsel["path"], morsel["httponly"], morsel["secure"], morsel["samesite"]) == \
        ("43200", "/", True, True, "Strict")
    assert not morsel["domain"]  # a __Host- cookie may not have one

    plain = p.cookie_header(value, secure=False)
    assert plain == f"npts_roll_session={value}; Max-Age=43200; Path=/; HttpOnly; SameSite=Strict"
    with pytest.raises(PairingError):
        p.cookie_header("a;b")


def test_a_device_name_keeps_no_control_character_and_is_cut() -> None:
    from npts_roll.dashboard.pairing import MAX_DEVICE_NAME_CHARS, device_name

    assert device_name("tablet\x1b[2J\x1b]0;owned\x07 B\r\nfake line") == "tablet[2J]0;owned Bfake line"
    assert device_name("x" * 1000) == "x" * MAX_DEVICE_NAME_CHARS
    p = Pairing(TOKEN)
    p.open_session("\x1b[31mred")
    assert p.sessions()[0]["device"] == "[31mred"


def test_the_session_is_found_in_a_cookie_header() -> None:
    assert session_from_cookies(f"theme=dark; {COOKIE_SECURE}=abc123; other=1") == "abc123"
    assert session_from_cookies(f"{COOKIE_PLAIN}=abc123") is None
    assert session_from_cookies(f"{COOKIE_PLAIN}=abc123", secure=False) == "abc123"
    assert session_from_cookies(None) is None and session_from_cookies("") is None
    assert session_from_cookies('bad"cookie') is None


def test_a_script_presents_the_token_as_a_bearer_header_or_a_query() -> None:
    assert presented_token("/", f"Bearer {TOKEN}") == TOKEN
    assert presented_token("/", f"bearer   {TOKEN} ") == TOKEN
    assert presented_token(f"/?token={TOKEN}") == TOKEN
    assert presented_token(f"/ws?x=1&token={TOKEN}", None) == TOKEN
    assert presented_token(f"/?token={TOKEN}", "Basic dXNlcjpwYXNz") == TOKEN
    assert presented_token("/?token=other-token-other-token", f"Bearer {TOKEN}") == TOKEN  # the header wins
    assert presented_token("/") is None and presented_token("/", "Bearer ") is None
    assert presented_token("/?token=") == ""


# -- pairing URL and QR ---------------------------------------------------------------------


def test_the_pairing_url_keeps_the_token_out_of_requests() -> None:
    url = pairing_url("https://vm.local:8765", TOKEN)
    assert url == f"https://vm.local:8765/#token={TOKEN}"
    parts = urlsplit(url)
    # What a browser puts on the wire is the path and query: no token in either.
    assert TOKEN not in parts.path + parts.query
    assert pairing_url("https://[::1]:8765/dash/?v=2", TOKEN) == f"https://[::1]:8765/dash/?v=2#token={TOKEN}"
    with pytest.raises(PairingError, match="not an http"):
        pairing_url("vm.local:8765", TOKEN)


def _decode(text: str) -> list[str]:
    """What a camera reads from the console: drawn half blocks light, blanks dark (a dark terminal)."""
    halves = {"█": (1, 1), "▀": (1, 0), "▄": (0, 1), " ": (0, 0)}
    rows: list[list[int]] = []
    for line in text.rstrip("\n").split("\n"):
        rows.append([halves[c][0] for c in line])
        rows.append([halves[c][1] for c in line])
    image = np.kron(np.array(rows, dtype=np.uint8) * 255, np.ones((4, 4), dtype=np.uint8))
    return [b.text for b in zxingcpp.read_barcodes(image) if b.format == zxingcpp.BarcodeFormat.QRCode]


def test_the_console_qr_code_scans_as_the_pairing_url() -> None:
    url = pairing_url("https://npts-node-07.local:8765/", new_token())
    text = qr_terminal(url)
    assert _decode(text) == [url]
    qr = segno.make_qr(url, error="m", boost_error=False)
    lines = text.rstrip("\n").split("\n")
    modules = qr.symbol_size(border=4)[0]  # modules across, quiet zone included
    assert {len(line) for line in lines} == {modules}
    assert len(lines) == (modules + 1) // 2
    assert set(text) <= {"█", "▀", "▄", " ", "\n"}  # no colour codes in a log file
    # A longer URL (an IPv6 host) needs a bigger code and still scans.
    long_url = pairing_url("https://[2001:db8:1234:5678:9abc:def0:1234:5678]:8765/", new_token())
    assert _decode(qr_terminal(long_url)) == [long_url]
    assert segno.make_qr(long_url, error="m").version > qr.version
