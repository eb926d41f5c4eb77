"""Fault injection: real signals to real CLI subprocesses, full and read-only filesystems, files
where directories should be, and numpy/matplotlib warnings turned into errors.

Each case asserts the exit status, exactly one line on stderr, that no process of the command is
left (every process the command started shares its session, ``start_new_session=True``; found by
scanning /proc), and that the outputs are complete and readable or absent.

The signals are timed by what the command has done, not by the clock: the process has mapped
numpy (the verb's module is importing), the staging directory and the report worker exist (the
run is under way), predictions.mcap is being written in the staging directory (late).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from npts_roll.io.bags import open_bag, write_bag
from npts_roll.io.cdr import ImuBatch, encode_imu_batch

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "arterial_small"
GRAVITY = np.array([0.0, 0.0, 9.81])  # specific force of an IMU at rest, z up [m/s^2]
OUTPUTS = ("predictions.mcap", "psd.csv", "report.png", "summary.json")


# --- processes --------------------------------------------------------------------------------


def spawn(*args: str, python_flags: tuple[str, ...] = ()) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, *python_flags, "-m", "npts_roll.cli.main", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def run_cli(*args: str, python_flags: tuple[str, ...] = ()) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *python_flags, "-m", "npts_roll.cli.main", *args], capture_output=True,
                          text=True, timeout=300)


def _stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name: state, ppid, pgrp, session, ..."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()


def live_in_session(sid: int) -> list[int]:
    """Processes of session ``sid`` that still run (a zombie has ended, it only awaits reaping)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            fields = _stat(int(entry.name))
            if fields is not None and int(fields[3]) == sid and fields[0] != "Z":
                found.append(int(entry.name))
    return found


def children_of(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            fields = _stat(int(entry.name))
            if fields is not None and int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def wait_until(what: str, condition: Callable[[], bool], proc: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return
        if proc.poll() is not None:
            out, err = proc.communicate(timeout=30)
            raise AssertionError(f"the command ended ({proc.returncode}) before {what}:\n{out}\n{err}")
        time.sleep(0.002)
    proc.kill()
    raise AssertionError(f"no {what} within {timeout_s} s")


def finish(proc: subprocess.Popen[str], timeout_s: float = 30.0) -> tuple[int, str, str]:
    """communicate(): returns only once nobody holds the pipes, so no process may keep them."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError(f"stdout/stderr still held {timeout_s} s after the signal") from None
    return proc.returncode, out, err


def assert_nothing_left(sid: int, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while live_in_session(sid) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = live_in_session(sid)
    for pid in left:  # do not leave them to the next test either
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    assert not left, f"processes outlived the command: {left}"


def one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr and "Warning" not in stderr, stderr
    return lines[0]


def maps_numpy(pid: int) -> bool:
    try:
        return "numpy" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def staging(out: Path) -> list[Path]:
    return list(out.glob(".partial-*")) if out.is_dir() else []


def assert_complete_or_absent(out: Path) -> bool:
    """True when ``out`` holds a complete, readable run; otherwise it must be absent or empty."""
    if not (out / "summary.json").exists():
        assert not out.exists() or not any(out.iterdir()), sorted(p.name for p in out.iterdir())
        return False
    assert not staging(out)
    summary = json.loads((out / "summary.json").read_text())
    with open_bag(out / "predictions.mcap") as src:
        counts = src.topic_message_counts()
    assert counts["/patient/accel"] == summary["answered"]
    # One-sided Welch spectra: nfft / 2 + 1 rows, from 0 Hz to Nyquist.
    psd = np.loadtxt(out / "psd.csv", delimiter=",", skiprows=1)
    assert psd.shape[0] == summary["welch"]["nfft"] // 2 + 1
    assert psd[-1, 0] == pytest.approx(summary["fs_hz"] / 2, rel=1e-7)  # psd.csv keeps 8 digits
    assert (out / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return True


# --- interrupts -------------------------------------------------------------------------------


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_during_start_up_is_one_line(tmp_path: Path, sig: signal.Signals, status: int) -> None:
    out = tmp_path / "out"
    proc = spawn("replay", str(BUNDLED), "--offline", "--out", str(out))
    # numpy is mapped: the verb's module is importing (cli.py itself imports no numpy).
    wait_until("numpy import", lambda: maps_numpy(proc.pid), proc)
    proc.send_signal(sig)
    code, _, err = finish(proc)
    assert code == status, err
    assert one_line(err) == f"npts-roll replay: interrupted by {sig.name}"
    assert not out.exists()
    assert_nothing_left(proc.pid)


@pytest.mark.parametrize(("sig", "status", "to_group"),
                         [(signal.SIGINT, 130, False), (signal.SIGTERM, 143, False), (signal.SIGINT, 130, True)],
                         ids=["SIGINT", "SIGTERM", "Ctrl-C to the process group"])
def test_a_signal_mid_run_ends_the_report_worker_and_removes_what_was_written(
    tmp_path: Path, sig: signal.Signals, status: int, to_group: bool
) -> None:
    out = tmp_path / "out"
    proc = spawn("replay", str(BUNDLED), "--offline", "--out", str(out))
    wait_until("the staging directory and the report worker", lambda: bool(staging(out) and children_of(proc.pid)),
               proc)
    worker = children_of(proc.pid)
    if to_group:  # as a terminal's Ctrl-C does: the worker gets it too, and leaves it to its parent
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    code, _, err = finish(proc)
    assert code == status, err
    line = one_line(err)
    assert line.startswith(f"npts-roll replay: interrupted by {sig.name}") and f"nothing was written to {out}" in line
    assert not out.exists()  # the run created it, and removed it
    assert_nothing_left(proc.pid)
    assert all(_stat(pid) is None or _stat(pid)[0] == "Z" for pid in worker)  # type: ignore[index]


def test_a_late_sigterm_while_writing_leaves_a_complete_run_or_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()  # an existing, empty directory is kept, and left empty
    proc = spawn("replay", str(BUNDLED), "--offline", "--out", str(out))
    wait_until("predictions.mcap being written in the staging directory",
               lambda: any(any(s.glob("predictions.mcap*")) for s in staging(out)), proc)
    proc.send_signal(signal.SIGTERM)
    code, _, err = finish(proc)
    assert code == 143, err
    line = one_line(err)
    complete = assert_complete_or_absent(out)
    # Either way the message says which: a signal during the final renames waits for them.
    assert (f"the outputs in {out} are complete" if complete else f"nothing was written to {out}") in line
    assert out.is_dir()
    assert_nothing_left(proc.pid)


def test_sigkill_leaves_no_process_and_the_next_run_into_the_same_directory_works(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = spawn("replay", str(BUNDLED), "--offline", "--out", str(out))
    wait_until("predictions.mcap being written in the staging directory and the worker",
               lambda: any(any(s.glob("predictions.mcap*")) for s in staging(out)) and bool(children_of(proc.pid)),
               proc)
    proc.send_signal(signal.SIGKILL)
    code, _, _ = finish(proc)  # the worker holds neither pipe: this returns
    assert code == -signal.SIGKILL
    assert_nothing_left(proc.pid)  # the worker died with its parent (PR_SET_PDEATHSIG)
    assert staging(out)  # a SIGKILL cannot clean up ...
    again = run_cli("replay", str(BUNDLED), "--offline", "--out", str(out), "--no-plot")
    assert again.returncode == 0, again.stderr  # ... but the stale staging directory does not block a rerun
    assert not staging(out) and (out / "summary.json").exists()


FINALIZER_SCRIPT = """
import signal, sys, time
from npts_roll.cli import main as cli
signal.signal(signal.SIGINT, cli._raise_interrupt)
class Dropped:
    def __del__(self):
        cli._raise_interrupt(signal.SIGINT, sys._getframe())  # as if SIGINT came in right here
try:
    Dropped()  # dropped at once: __del__ runs, and an exception raised in it would be ignored
    time.sleep(10)
    print("ran on")
except KeyboardInterrupt:
    print("interrupted")
"""


def test_a_signal_that_lands_in_a_finalizer_is_not_lost() -> None:
    done = subprocess.run([sys.executable, "-c", FINALIZER_SCRIPT], capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "interrupted" and done.stderr == "", done.stdout + done.stderr


# --- output faults ----------------------------------------------------------------------------


@contextlib.contextmanager
def tmpfs(path: Path, options: str) -> Iterator[Path]:
    """A tmpfs at ``path`` (CI runs as root, where a read-only *directory* stops nothing)."""
    path.mkdir()
    if shutil.which("mount") is None or shutil.which("umount") is None:
        pytest.skip("no mount/umount command on this machine")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or done.returncode}); needs root in a "
                    "namespace that allows mount")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=True)


def test_replay_into_a_full_filesystem_is_one_line_and_leaves_nothing(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "full", "size=64k") as mnt:
        out = mnt / "o"
        done = run_cli("replay", str(BUNDLED), "--offline", "--out", str(out))
        assert done.returncode == 2, done.stderr
        line = one_line(done.stderr)
        assert str(out) in line and "No space left on device" in line
        assert list(mnt.iterdir()) == []
        # Into the mount point itself: it stays empty, so a rerun is refused for lack of space,
        # not because a report.png of the failed run is in the way.
        for _ in range(2):
            done = run_cli("replay", str(BUNDLED), "--offline", "--out", str(mnt))
            assert done.returncode == 2 and "No space left on device" in one_line(done.stderr)
            assert list(mnt.iterdir()) == []


def test_replay_out_of_inodes_names_the_users_path_not_the_staging_one(tmp_path: Path) -> None:
    # Room for the staging directory only: the bag writer itself cannot create predictions.mcap.
    with tmpfs(tmp_path / "inodes", "size=4m,nr_inodes=2") as mnt:
        done = run_cli("replay", str(BUNDLED), "--offline", "--out", str(mnt), "--no-plot")
        assert done.returncode == 2, done.stderr
        line = one_line(done.stderr)
        assert f"{mnt / 'predictions.mcap'}: No space left on device" in line and ".partial-" not in line
        assert list(mnt.iterdir()) == []


def test_replay_into_a_read_only_filesystem_is_one_line(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "ro", "ro,size=64k") as mnt:
        for out in (mnt / "o", mnt):
            done = run_cli("replay", str(BUNDLED), "--offline", "--out", str(out))
            assert done.returncode == 2, done.stderr
            line = one_line(done.stderr)
            assert str(out) in line and "Read-only file system" in line


def test_replay_out_is_a_file_or_under_a_file(tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    done = run_cli("replay", str(BUNDLED), "--offline", "--out", str(afile))
    assert done.returncode == 2
    assert one_line(done.stderr) == f"npts-roll replay: error: output directory {afile} is a file; choose a directory path"
    done = run_cli("replay", str(BUNDLED), "--offline", "--out", str(afile / "x" / "y"))
    assert done.returncode == 2
    line = one_line(done.stderr)
    assert str(afile / "x" / "y") in line and f"{afile} is a file, not a directory" in line
    assert afile.read_text() == "keep me" and sorted(tmp_path.iterdir()) == [afile]


def test_a_bad_input_bag_removes_the_output_directory_it_created(tmp_path: Path) -> None:
    out = tmp_path / "a" / "b"
    done = run_cli("replay", str(tmp_path / "missing"), "--offline", "--out", str(out))
    assert done.returncode == 2 and "does not exist" in one_line(done.stderr)
    assert list(tmp_path.iterdir()) == []  # neither b nor a


def test_fit_output_paths_are_checked_before_the_fit(tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("")
    started = time.monotonic()
    done = run_cli("fit", str(BUNDLED), "--out", str(tmp_path))
    assert done.returncode == 2
    assert one_line(done.stderr) == f"npts-roll fit: error: parameter file {tmp_path} is a directory; give a file name"
    done = run_cli("fit", str(BUNDLED), "--plot", str(afile / "fit.png"))
    assert done.returncode == 2
    assert f"cannot write plot {afile / 'fit.png'}: {afile} is a file, not a directory" in one_line(done.stderr)
    done = run_cli("fit", str(BUNDLED), "--out", str(tmp_path / "nodir" / "p.yaml"))
    assert done.returncode == 2 and f"directory {tmp_path / 'nodir'} does not exist" in one_line(done.stderr)
    # Refused before the data are read: these three took import time, not three fits.
    assert time.monotonic() - started < 60.0
    assert sorted(tmp_path.iterdir()) == [afile]


def test_fit_into_a_full_filesystem_writes_neither_file(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "full", "size=64k") as mnt:  # the plot (~130 kB) does not fit
        done = run_cli("fit", str(BUNDLED), "--out", str(mnt / "p.yaml"), "--plot", str(mnt / "fit.png"))
        assert done.returncode == 2, done.stderr
        line = one_line(done.stderr)
        assert str(mnt / "fit.png") in line and "No space left on device" in line
        assert list(mnt.iterdir()) == []


def test_fit_into_a_read_only_filesystem_is_refused_up_front(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "ro", "ro,size=64k") as mnt:
        done = run_cli("fit", str(BUNDLED), "--out", str(mnt / "p.yaml"))
        assert done.returncode == 2
        assert f"cannot write parameter file {mnt / 'p.yaml'}: {mnt} is not writable" in one_line(done.stderr)


# --- stray warnings ---------------------------------------------------------------------------


def _imu(stamps: np.ndarray, acc: np.ndarray, gyro: np.ndarray) -> ImuBatch:
    n = len(stamps)
    return ImuBatch(stamps, np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), np.zeros((n, 9)), gyro, np.zeros((n, 9)), acc,
                    np.zeros((n, 9)), "imu")


def write_three_imu_bag(path: Path, stamps_ns: np.ndarray, make: Callable[[str], tuple[np.ndarray, np.ndarray]]) -> Path:
    with write_bag(path, storage="mcap") as sink:
        for topic in ("/floor/imu", "/npts/imu", "/patient/imu"):
            acc, gyro = make(topic)
            sink.add_topic(topic, "sensor_msgs/msg/Imu")
            log_ns = np.arange(len(stamps_ns), dtype=np.int64) * 2_000_000 + 1_000_000_000  # receive order
            sink.write_raw_batch(topic, log_ns, encode_imu_batch(_imu(stamps_ns, acc, gyro)))
    return path


def test_stamps_strictly_backwards_are_one_line_with_warnings_as_errors(tmp_path: Path) -> None:
    n, rng = 3000, np.random.default_rng(11)
    stamps = (10**12 - np.arange(n) * 2_000_000).astype(np.int64)  # 500 Hz, every stamp earlier than the last
    bag = write_three_imu_bag(tmp_path / "back", stamps, lambda _: (rng.normal(0, 0.05, (n, 3)) + GRAVITY,
                                                                   rng.normal(0, 0.005, (n, 3))))
    done = run_cli("replay", str(bag), "--offline", "--out", str(tmp_path / "o"), python_flags=("-W", "error"))
    assert done.returncode == 2
    assert "never increase" in one_line(done.stderr)
    assert not (tmp_path / "o").exists()


def test_constant_signals_give_no_warning(tmp_path: Path) -> None:
    n = 30000  # 60 s at 500 Hz
    stamps = (np.arange(n) * 2_000_000 + 10**9).astype(np.int64)
    # All zero (no gravity either): every PSD is exactly zero, so nothing moves the model's spectra.
    zero = write_three_imu_bag(tmp_path / "zero", stamps, lambda _: (np.zeros((n, 3)), np.zeros((n, 3))))
    done = run_cli("fit", str(zero), python_flags=("-W", "error"))
    assert done.returncode == 2
    assert "cannot identify K_n_per_m" in one_line(done.stderr)
    # A moving floor under body IMUs that read a constant: zero-variance channels in the coherence.
    rng = np.random.default_rng(5)

    def still_bodies(topic: str) -> tuple[np.ndarray, np.ndarray]:
        if topic == "/floor/imu":
            return rng.normal(0, 0.05, (n, 3)) + GRAVITY, rng.normal(0, 0.005, (n, 3))
        return np.tile([0.0, 0.0, 9.81], (n, 1)), np.zeros((n, 3))

    still = write_three_imu_bag(tmp_path / "still", stamps, still_bodies)
    done = run_cli("fit", str(still), python_flags=("-W", "error"))
    assert done.returncode == 2
    assert "do not respond to the floor" in one_line(done.stderr)
    out = tmp_path / "o"
    done = run_cli("replay", str(zero), "--offline", "--out", str(out), python_flags=("-W", "error"))
    # The report draws zero PSDs without a library warning (the run's own caveats are its lines).
    others = [line for line in done.stderr.splitlines() if not line.startswith("npts-roll replay: warning: ")]
    assert done.returncode == 0 and others == [], done.stderr
    assert assert_complete_or_absent(out)
