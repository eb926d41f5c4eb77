"""The built wheel installs on its own: every module, the parameter file, the ament marker.

A wheel is built from this checkout (no build isolation: the pinned setuptools), installed
(not editable) into a fresh venv, and run from a directory outside the checkout, so nothing can
be imported from the source tree by accident. The fresh venv reuses the test venv's third-party
packages through a ``.pth`` file instead of downloading them again.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import sysconfig
import threading
import time
import urllib.request
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "arterial_small"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    build = tmp_path_factory.mktemp("build")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(out),
         str(REPO)],
        check=True, capture_output=True, text=True, timeout=300, cwd=build,
    )
    wheels = sorted(out.glob("npts_roll-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_the_wheel_carries_every_module_and_data_file(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    sources = {p.relative_to(REPO).as_posix() for p in (REPO / "npts_roll").rglob("*.py")}
    missing = sorted(s for s in sources if s not in names)
    assert not missing, f"modules missing from the wheel: {missing}"
    data = {n.split(".data/data/", 1)[1] for n in names if ".data/data/" in n}
    assert "share/ament_index/resource_index/packages/npts_roll" in data
    assert "share/npts_roll/package.xml" in data
    assert "share/npts_roll/config/npts_roll.yaml" in data
    assert "share/npts_roll/config/foxglove_layout.json" in data
    # The dashboard's page is package data, every file of it.
    static = {p.relative_to(REPO).as_posix() for p in (REPO / "npts_roll" / "dashboard" / "static").iterdir()}
    assert {"npts_roll/dashboard/static/index.html", "npts_roll/dashboard/static/uPlot.LICENSE.txt"} <= static
    assert static <= names, sorted(static - names)


@dataclass(frozen=True)
class Installed:
    venv: Path
    purelib: Path
    env: dict[str, str]
    work: Path


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Installed:
    """The wheel installed (not editable) into a fresh venv, and a working directory outside the checkout."""
    venv = tmp_path_factory.mktemp("venv") / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    purelib = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  check=True, capture_output=True, text=True).stdout.strip())
    # Third-party packages from the test venv, but never this checkout: its editable finder is
    # left out by listing the directory itself (addsitedir would run its .pth files).
    deps = Path(sysconfig.get_paths()["purelib"])
    (purelib / "zz_test_deps.pth").write_text(f"{deps}\n")
    # No PYTHONPATH anywhere below: a checkout on it would count as installed and be imported.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", str(wheel)],
        check=True, capture_output=True, text=True, timeout=300, env=env,
    )
    work = tmp_path_factory.mktemp("elsewhere")
    return Installed(venv, purelib, env, work)


def test_the_wheel_installs_into_a_fresh_venv_and_runs(installed: Installed, tmp_path: Path) -> None:
    venv, purelib, env, work = installed.venv, installed.purelib, installed.env, installed.work
    py = venv / "bin" / "python"
    where = subprocess.run([str(py), "-c", "import npts_roll, json; print(json.dumps(npts_roll.__file__))"],
                           check=True, capture_output=True, text=True, cwd=work, env=env)
    assert Path(json.loads(where.stdout)).is_relative_to(purelib), where.stdout
    cli = venv / "bin" / "npts-roll"
    modes = subprocess.run([str(cli), "modes", "--json"], capture_output=True, text=True, cwd=work, env=env,
                           timeout=300)
    assert modes.returncode == 0, modes.stderr
    natural = sorted(json.loads(modes.stdout)["undamped_hz"])
    # Sec. 5 of the paper: 4.11, 8.33 and 9.26 Hz, within the 1.5 % that docs/model.md explains.
    assert natural == pytest.approx([4.11, 8.33, 9.26], rel=0.015)
    replay = subprocess.run([str(cli), "replay", str(BUNDLED), "--offline", "--out", str(tmp_path / "out"),
                             "--no-plot"], capture_output=True, text=True, cwd=work, env=env, timeout=600)
    assert replay.returncode == 0, replay.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["unaccounted"] == 0
    assert summary["answered"] == summary["messages_read"]
    assert (venv / "share" / "npts_roll" / "config" / "npts_roll.yaml").is_file()
    assert (venv / "share" / "ament_index" / "resource_index" / "packages" / "npts_roll").is_file()
    assert (venv / "bin" / "roll_node").is_file() or (venv / "lib" / "npts_roll" / "roll_node").is_file()


def test_the_installed_dashboard_serves_its_page(installed: Installed) -> None:
    # Its static files come from the installed package (importlib.resources), not from a checkout.
    cli = installed.venv / "bin" / "npts-roll"
    proc = subprocess.Popen([str(cli), "dashboard", "--namespace", f"/wheel_{os.getpid()}", "--port", "0",
                             "--foxglove-port", "0"], cwd=installed.work, env=installed.env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
    reader.start()
    try:
        deadline = time.monotonic() + 120
        match = None
        while match is None and time.monotonic() < deadline and proc.poll() is None:
            match = next((m for line in list(lines) if (m := re.search(r"page http://localhost:(\d+)/", line))), None)
            time.sleep(0.1)
        assert match is not None, "".join(lines)
        with urllib.request.urlopen(f"http://127.0.0.1:{match[1]}/", timeout=30) as page:
            assert page.read() == (REPO / "npts_roll" / "dashboard" / "static" / "index.html").read_bytes()
        with urllib.request.urlopen(f"http://127.0.0.1:{match[1]}/uPlot.iife.min.js", timeout=30) as lib:
            assert lib.read().startswith(b"/*! https://github.com/leeoniya/uPlot")
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
        reader.join(timeout=5)
    assert code == 130, "".join(lines)
    assert (installed.venv / "share" / "npts_roll" / "config" / "foxglove_layout.json").is_file()
