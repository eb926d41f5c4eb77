"""A start that never hangs: Fast DDS shared-memory segments, the start-up check, the watchdog,
signals during the join, and ``npts-roll doctor``.

The hang is real: a zeroed file under a port segment's name makes every participant that opens it
spin for ever in the middleware. It is only ever made inside a private mount namespace with its
own tmpfs on /dev/shm (``unshare --mount`` as root), never in the machine's /dev/shm, where it
would hang every ROS process of every user. Inside, the transports are Fast DDS's defaults
(shared memory included), as a user's are. The pure tests of :mod:`npts_roll.io.dds_shm` work on
files in ``tmp_path``.
"""

from __future__ import annotations

import json
import mmap
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from npts_roll.io import dds_shm

REPO = Path(__file__).resolve().parents[1]
PORT_BYTES = 52400  # a Fast DDS 2.14 port segment's size, as the middleware makes it (seen in /dev/shm)


# --- the pure scan, on files in tmp_path ---------------------------------------------------------


def _segment(path: Path, state: int | None, size: int = PORT_BYTES, age_s: float = 10.0) -> Path:
    """A file laid out as boost.interprocess lays out a managed segment: the state uint32 first."""
    data = bytearray(size)
    if state is not None:
        data[:4] = struct.pack("<I", state)
    path.write_bytes(bytes(data))
    t = time.time() - age_s
    os.utime(path, (t, t))
    return path


def _holder(*paths: Path, mode: str = "lock") -> subprocess.Popen[str]:
    """Another process that holds an flock on each path (``lock``) or maps each (``map``)."""
    code = textwrap.dedent(f"""
        import fcntl, mmap, os, sys, time
        keep = []
        for p in {[str(p) for p in paths]!r}:
            f = open(p, "r+b")
            if {mode!r} == "lock":
                fcntl.flock(f, fcntl.LOCK_EX)
            else:
                keep.append(mmap.mmap(f.fileno(), 0))
            keep.append(f)
        print("held", flush=True)
        time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_scan_tells_dead_owners_segments_from_living_ones(tmp_path: Path) -> None:
    # Hand-made layout: what the header says and who holds what is written here, not derived.
    zeroed = _segment(tmp_path / "fastrtps_port7000", state=None, size=0)
    half = _segment(tmp_path / "fastrtps_port7411", state=1)
    dead = _segment(tmp_path / "fastrtps_port7413", state=2)
    (tmp_path / "fastrtps_port7413_el").touch()
    (tmp_path / "sem.fastrtps_port7413_mutex").touch()
    live = _segment(tmp_path / "fastrtps_port7415", state=2)
    (tmp_path / "fastrtps_port7415_el").touch()
    mapped = _segment(tmp_path / "fastrtps_0123456789abcdef", state=2)
    # A dead listener's port that a living peer still maps (to write to it): its lock decides.
    peer_mapped = _segment(tmp_path / "fastrtps_port7419", state=2)
    (tmp_path / "fastrtps_port7419_el").touch()
    young = _segment(tmp_path / "fastrtps_port7417", state=0, age_s=0.0)
    (tmp_path / "lttng-ust-wait-6").touch()  # not Fast DDS's: never listed
    lock_holder = _holder(tmp_path / "fastrtps_port7415_el")
    map_holder = _holder(mapped, peer_mapped, mode="map")
    try:
        found = dds_shm.scan(tmp_path)
        by = {s.name: s for s in found.segments}
        assert sorted(by) == sorted(p.name for p in (zeroed, half, dead, live, mapped, peer_mapped, young))
        assert by[zeroed.name].state is None and by[zeroed.name].hangs_openers
        assert by[half.name].state == 1 and by[half.name].hangs_openers
        assert by[dead.name].initialised and not by[dead.name].owned
        assert by[live.name].locked and by[live.name].owned
        assert by[mapped.name].mapped_by == (map_holder.pid,) and by[mapped.name].owned
        assert by[peer_mapped.name].mapped_by == (map_holder.pid,) and not by[peer_mapped.name].owned
        assert {s.name for s in found.hanging()} == {zeroed.name, half.name, young.name}
        # The young never-initialised one may be its maker's, still writing it.
        assert {s.name for s in found.stale()} == {zeroed.name, half.name, dead.name, peer_mapped.name}

        removed = dds_shm.remove(found.stale(), tmp_path)
        assert {s.name for s in removed} == {zeroed.name, half.name, dead.name, peer_mapped.name}
        left = sorted(p.name for p in tmp_path.iterdir())
        assert left == sorted(["fastrtps_port7415", "fastrtps_port7415_el", "fastrtps_0123456789abcdef",
                               "fastrtps_port7417", "lttng-ust-wait-6"])
    finally:
        for p in (lock_holder, map_holder):
            p.kill()
            p.wait(timeout=10)
    # Its owner gone, the live port's lock is free: now it is a dead owner's.
    assert "fastrtps_port7415" in {s.name for s in dds_shm.scan(tmp_path).stale()}


def test_remove_keeps_a_segment_whose_lock_was_taken_since_the_scan(tmp_path: Path) -> None:
    seg = _segment(tmp_path / "fastrtps_port7421", state=2)
    (tmp_path / "fastrtps_port7421_el").touch()
    stale = dds_shm.scan(tmp_path).stale()
    assert [s.name for s in stale] == [seg.name]
    holder = _holder(tmp_path / "fastrtps_port7421_el")
    try:
        assert dds_shm.remove(stale, tmp_path) == []
        assert seg.exists()
    finally:
        holder.kill()
        holder.wait(timeout=10)


def test_lock_probe_never_creates_a_lock_file(tmp_path: Path) -> None:
    assert not dds_shm.is_locked(tmp_path / "absent_el")
    assert not (tmp_path / "absent_el").exists()


def test_mapped_files_keys_by_inode_not_by_name(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    a = _segment(tmp_path / "a" / "fastrtps_port7000", state=2)
    b_dir = tmp_path / "b"
    b_dir.mkdir()
    b = _segment(b_dir / "fastrtps_port7000", state=2)
    holder = _holder(a, mode="map")
    try:
        maps, _ = dds_shm.mapped_files()
        assert maps.get(dds_shm.file_id(a)) == {holder.pid}
        assert dds_shm.file_id(b) not in maps  # same name, another file: not owned
        assert dds_shm.scan(b_dir).segments[0].mapped_by == ()
    finally:
        holder.kill()
        holder.wait(timeout=10)
    with open(a, "rb") as f:  # this process's own mappings never count as an owner
        m = mmap.mmap(f.fileno(), 0, prot=mmap.PROT_READ)
        try:
            assert dds_shm.scan(a.parent).segments[0].mapped_by == ()
        finally:
            m.close()


# --- in a private /dev/shm -----------------------------------------------------------------------


def _private_shm_reason() -> str:
    if os.geteuid() != 0:
        return "a private /dev/shm needs root (unshare --mount and a tmpfs mount)"
    if shutil.which("unshare") is None:
        return "no unshare(1) on this machine"
    probe = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c",
                            "mount -t tmpfs tmpfs /dev/shm && touch /dev/shm/probe && ls /dev/shm"],
                           capture_output=True, text=True, timeout=20)
    if probe.returncode != 0 or probe.stdout.split() != ["probe"]:
        return f"unshare --mount with a tmpfs on /dev/shm failed here: {probe.stderr.strip()}"
    return ""


_REASON = _private_shm_reason() if sys.platform == "linux" else "Linux only (/dev/shm, unshare)"


def private(test):  # type: ignore[no-untyped-def]
    """A test in a private /dev/shm: it starts nodes (slow, out of the quick tier), root only."""
    return pytest.mark.slow(pytest.mark.skipif(bool(_REASON), reason=_REASON)(test))


def in_private_shm(driver: str, timeout_s: float = 120.0, **env: str) -> dict:
    """Run ``driver`` (Python) in a private mount namespace whose /dev/shm is a fresh tmpfs.

    The driver prints one JSON line last. Fast DDS's default transports there (shared memory
    included); loopback discovery and this test's domain, as everywhere.
    """
    environ = {k: v for k, v in os.environ.items() if k != "FASTDDS_BUILTIN_TRANSPORTS"}
    environ.update(env)
    environ["PYTHONPATH"] = str(REPO)
    prelude = textwrap.dedent(f"""
        import json, os, signal, struct, subprocess, sys, time
        from pathlib import Path
        assert os.listdir("/dev/shm") == [], os.listdir("/dev/shm")  # the private tmpfs, empty
        PY = {sys.executable!r}
        BIN = {str(Path(sys.executable).parent)!r}

        def zeroed(name, size={PORT_BYTES}, age_s=10.0):
            p = Path("/dev/shm") / name
            p.write_bytes(bytes(size))
            t = time.time() - age_s
            os.utime(p, (t, t))
            return p

        def state(path):
            return struct.unpack("<I", Path(path).read_bytes()[:4])[0]

        def node(*args, **kw):
            return subprocess.Popen([PY, "-m", "npts_roll.ros.node", *args], stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True, **kw)

        def wait_line(proc, text, timeout_s):
            import selectors
            sel = selectors.DefaultSelector()
            sel.register(proc.stdout, selectors.EVENT_READ)
            lines, deadline = [], time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if sel.select(timeout=0.2):
                    line = proc.stdout.readline()
                    if not line:
                        break
                    lines.append(line)
                    if text in line:
                        return True, lines
            return False, lines

        def maps_file(pid, name):
            try:
                return ("/dev/shm/" + name) in Path(f"/proc/{{pid}}/maps").read_text()
            except OSError:
                return False

        def finish(result):
            print(json.dumps(result), flush=True)
    """)
    script = prelude + textwrap.dedent(driver)
    proc = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c",
                           'mount -t tmpfs tmpfs /dev/shm && exec "$0" -c "$1"', sys.executable, script],
                          capture_output=True, text=True, timeout=timeout_s, env=environ, cwd=REPO)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@private
def test_a_zeroed_port_segment_hangs_the_join_and_the_watchdog_ends_it_with_one_line() -> None:
    # The hang as the issue saw it, reproduced: the start-up check off, a zeroed file under the
    # name of the port every participant opens. The watchdog names the file within its bound.
    r = in_private_shm("""
        seg = zeroed("fastrtps_port7000")
        t0 = time.monotonic()
        p = node(env={**os.environ, "NPTS_ROLL_SHM_CHECK": "off", "NPTS_ROLL_JOIN_TIMEOUT_S": "4"})
        hung = False
        while time.monotonic() - t0 < 60 and p.poll() is None and not hung:
            hung = maps_file(p.pid, seg.name)  # inside the middleware, on the zeroed file
            time.sleep(0.05)
        try:
            code = p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            code = "hung"
        out = p.stdout.read()
        finish({"hung": hung, "code": code, "out": out, "s": time.monotonic() - t0})
    """)
    assert r["hung"], r
    assert r["code"] == -signal.SIGTERM, r  # a shell reports it as 143
    lines = [line for line in r["out"].splitlines() if "did not join DDS within 4 s" in line]
    assert len(lines) == 1 and "/dev/shm/fastrtps_port7000" in lines[0] and "npts-roll doctor" in lines[0], r
    assert "ready" not in r["out"]


@private
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_a_hung_join_ends_the_node_within_2_s(sig: int) -> None:
    r = in_private_shm(f"""
        seg = zeroed("fastrtps_port7000")
        env = {{**os.environ, "NPTS_ROLL_SHM_CHECK": "off", "NPTS_ROLL_JOIN_TIMEOUT_S": "0"}}
        # Through a shell, which reports the status as users see it.
        p = subprocess.Popen(["sh", "-c", PY + ' -m npts_roll.ros.node & echo $! ; wait $! ; echo "status=$?"'],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        pid = int(p.stdout.readline())
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and not maps_file(pid, seg.name):
            time.sleep(0.05)
        in_join = maps_file(pid, seg.name)
        time.sleep(max(1.0, 8.0 - (time.monotonic() - t0)))  # 8 s into the start (the target), inside the join
        os.kill(pid, {int(sig)})
        t1 = time.monotonic()
        try:
            out, _ = p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            os.kill(pid, signal.SIGKILL)
            out, _ = p.communicate(timeout=10)
        finish({{"in_join": in_join, "took_s": time.monotonic() - t1, "out": out}})
    """)
    assert r["in_join"], r
    assert r["took_s"] < 2.0, r
    assert f"status={128 + sig}" in r["out"], r


@private
def test_the_node_removes_a_dead_makers_segment_and_starts() -> None:
    r = in_private_shm("""
        seg = zeroed("fastrtps_port7000")
        t0 = time.monotonic()
        p = node()
        up, lines = wait_line(p, "roll_node ready", 60)
        took = time.monotonic() - t0
        after = state(seg) if seg.exists() else None
        p.send_signal(signal.SIGINT)
        code = p.wait(timeout=30)
        lines += p.stdout.readlines()
        finish({"up": up, "took_s": took, "lines": lines, "state_after": after, "code": code})
    """)
    assert r["up"], r
    removed = [line for line in r["lines"] if "removed /dev/shm/fastrtps_port7000" in line]
    assert len(removed) == 1 and "uninitialised, no living owner" in removed[0], r
    assert r["state_after"] == dds_shm.STATE_INITIALISED, r  # made anew, properly, by the middleware
    assert r["code"] == 130, r


@private
def test_the_node_exits_2_naming_a_never_initialised_segment_a_living_process_holds() -> None:
    r = in_private_shm("""
        seg = zeroed("fastrtps_port7000")
        lock = Path(str(seg) + "_el")
        lock.touch()
        holder = subprocess.Popen([PY, "-c", "import fcntl,sys,time; f=open(sys.argv[1]); "
                                   "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(90)",
                                   str(lock)], stdout=subprocess.PIPE, text=True)
        assert holder.stdout.readline().strip() == "held"
        t0 = time.monotonic()
        p = node()
        try:
            code = p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            code = "hung"
        took = time.monotonic() - t0
        out = p.stdout.read()
        holder.kill()
        holder.wait()
        finish({"code": code, "took_s": took, "out": out, "kept": seg.exists()})
    """)
    assert r["code"] == 2, r
    lines = [line for line in r["out"].splitlines() if line.strip()]
    assert len(lines) == 1, r  # one line, and nothing from the middleware
    assert lines[0].startswith("roll_node: error: would hang joining DDS: /dev/shm/fastrtps_port7000"), r
    assert "a living process owns it" in lines[0] and "npts-roll doctor" in lines[0], r
    assert r["kept"], r
    assert r["took_s"] < 15.0, r


@private
def test_doctor_removes_only_dead_owners_segments_while_a_node_keeps_running() -> None:
    r = in_private_shm("""
        before = set(os.listdir("/dev/shm"))
        live = node()
        up, _ = wait_line(live, "roll_node ready", 60)
        time.sleep(1.0)
        mine = set(os.listdir("/dev/shm"))
        # A second participant, killed only once it is up (a kill during its start is what leaves
        # a half-made segment; that one is written by hand below).
        other = subprocess.Popen([PY, "-c", "import rclpy,time; rclpy.init(); n=rclpy.create_node('victim'); "
                                  "p=n.create_publisher(__import__('std_msgs.msg').msg.String,'x',10); "
                                  "print('up', flush=True); time.sleep(90)"], stdout=subprocess.PIPE, text=True)
        assert other.stdout.readline().strip() == "up"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and set(os.listdir("/dev/shm")) == mine:
            time.sleep(0.1)
        time.sleep(1.0)
        victims = set(os.listdir("/dev/shm")) - mine
        other.kill()
        other.wait()
        half = zeroed("fastrtps_port7999")
        doc = subprocess.run([BIN + "/npts-roll", "doctor"], capture_output=True, text=True, timeout=60)
        left = set(os.listdir("/dev/shm"))
        alive = live.poll() is None
        # The node still serves: a new participant starts and sees it.
        probe = subprocess.run([PY, "-c", "import rclpy,time; rclpy.init(); n=rclpy.create_node('probe'); "
                                "t=time.monotonic()\\nwhile time.monotonic()-t<20 and 'roll_node' not in "
                                "n.get_node_names(): time.sleep(0.1)\\nprint('roll_node' in n.get_node_names())"],
                               capture_output=True, text=True, timeout=60)
        live.send_signal(signal.SIGINT)
        code = live.wait(timeout=30)
        finish({"up": up, "mine": sorted(mine - before), "victims": sorted(victims), "left": sorted(left),
                "doctor": doc.stdout + doc.stderr, "doctor_code": doc.returncode, "alive": alive,
                "probe": probe.stdout.strip(), "code": code})
    """, timeout_s=240)
    assert r["up"], r
    assert r["victims"], r  # the killed participant had segments of its own
    assert any(v.startswith("fastrtps_port") for v in r["victims"]), r
    assert set(r["mine"]) <= set(r["left"]), r  # every file of the running node kept
    assert not set(r["victims"]) & set(r["left"]), r  # every file of the dead one removed
    assert "fastrtps_port7999" not in r["left"], r
    assert "removed /dev/shm/fastrtps_port7999 (52400 bytes, uninitialised, no living owner)" in r["doctor"], r
    assert r["doctor_code"] == 0, r
    assert r["alive"] and r["probe"] == "True", r
    assert r["code"] == 130, r


def test_the_start_up_check_removes_a_dead_makers_segment_or_names_it(tmp_path: Path) -> None:
    from npts_roll.ros.startup import StartupError, check_segments

    seg = _segment(tmp_path / "fastrtps_port7000", state=0)
    # The test suite's helpers remove nothing: the check names the file and stops.
    with pytest.raises(StartupError, match=r"fastrtps_port7000 \(52400 bytes, uninitialised, no living owner\)"):
        check_segments("helper", tmp_path, remove=False)
    assert seg.exists()
    said = check_segments("roll_node", tmp_path)
    assert len(said) == 1 and said[0].startswith(f"roll_node: removed {seg}") and not seg.exists()
    assert check_segments("roll_node", tmp_path) == []  # nothing left to say
    # A young one may be its maker's, still writing it: named, kept.
    young = _segment(tmp_path / "fastrtps_port7001", state=0, age_s=0.0)
    with pytest.raises(StartupError, match="its maker may still be writing it"):
        check_segments("roll_node", tmp_path)
    assert young.exists()


@private
def test_every_dds_verb_exits_2_in_one_line_rather_than_hang() -> None:
    # The monitor, end-trip, a live replay and the dashboard: the node's bound and message too.
    r = in_private_shm(f"""
        seg = zeroed("fastrtps_port7000")
        lock = Path(str(seg) + "_el")
        lock.touch()
        holder = subprocess.Popen([PY, "-c", "import fcntl,sys,time; f=open(sys.argv[1]); "
                                   "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(200)",
                                   str(lock)], stdout=subprocess.PIPE, text=True)
        assert holder.stdout.readline().strip() == "held"
        verbs = {{
            "monitor": ["monitor", "--once", "--timeout", "30"],
            "end-trip": ["end-trip", "--timeout", "30"],
            "replay": ["replay", {str(REPO / "bags" / "arterial_small")!r}, "--topics", "/floor/imu"],
            "dashboard": ["dashboard", "--port", "0", "--foxglove-port", "0"],
        }}
        out = {{}}
        for verb, argv in verbs.items():
            t0 = time.monotonic()
            p = subprocess.Popen([BIN + "/npts-roll", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
            try:
                so, se = p.communicate(timeout=60)
                code = p.returncode
            except subprocess.TimeoutExpired:
                p.kill()
                so, se = p.communicate()
                code = "hung"
            out[verb] = {{"code": code, "s": time.monotonic() - t0, "stderr": se, "stdout": so}}
        holder.kill()
        holder.wait()
        finish(out)
    """, timeout_s=400)
    for verb, got in r.items():
        assert got["code"] == 2, (verb, got)
        assert got["s"] < 15.0, (verb, got)
        lines = [line for line in got["stderr"].splitlines() if line.strip()]
        assert len(lines) == 1, (verb, got)
        assert lines[0].startswith(f"npts-roll {verb}: error: would hang joining DDS: /dev/shm/fastrtps_port7000"), \
            (verb, got)
        assert "npts-roll doctor" in lines[0], (verb, got)


def test_doctor_dry_run_lists_and_exit_1_while_a_never_initialised_segment_is_held(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from npts_roll.cli.main import main

    dead = _segment(tmp_path / "fastrtps_port7413", state=2)
    (tmp_path / "fastrtps_port7413_el").touch()
    held = _segment(tmp_path / "fastrtps_port7000", state=0)
    (tmp_path / "fastrtps_port7000_el").touch()
    holder = _holder(tmp_path / "fastrtps_port7000_el")
    try:
        assert main(["doctor", "--dry-run", "--shm-dir", str(tmp_path)]) == 0
        out = capsys.readouterr()
        assert f"would remove {dead} (52400 bytes, initialised, no living owner)" in out.out
        assert dead.exists() and held.exists()
        assert main(["doctor", "--shm-dir", str(tmp_path)]) == 1  # the held one hangs every opener
        out = capsys.readouterr()
        assert f"removed {dead}" in out.out and not dead.exists()
        assert f"kept {held} (52400 bytes, uninitialised, locked by a living process)" in out.err
        assert held.exists()
    finally:
        holder.kill()
        holder.wait(timeout=10)
    assert main(["doctor", "--shm-dir", str(tmp_path)]) == 0  # its owner gone, it goes too
    assert not held.exists() and not (tmp_path / "fastrtps_port7000_el").exists()
