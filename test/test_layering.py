"""The layers are folders, and imports point down only (docs/layout.md).

``core`` < ``analysis``, ``sim`` < ``io`` < ``jobs`` < ``ros`` < ``cli``: a module may import its
own layer and the layers below it, never one above. Only ``ros/`` imports rclpy or ROS messages.
There is no import cycle between modules, counting imports inside functions too. The checks read
the source (``ast``), so an import that only runs on some path is seen as well; one more check
imports every module outside ``ros/`` in a fresh interpreter and finds rclpy not loaded.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "npts_roll"
#: Layer rank of each subpackage; equal ranks may not import each other.
RANK = {"core": 0, "analysis": 1, "sim": 1, "io": 2, "jobs": 3, "ros": 4, "dashboard": 4, "batch": 4, "cli": 5}
#: Modules still over the size limit, to be split by idea; the list may only shrink.
OVER_LIMIT: set[str] = set()
MAX_LINES = 700


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        parts = path.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(name: str, path: Path) -> set[str]:
    """Absolute names of every module ``name`` imports (top level or in a function)."""
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            found.add(target)
            found.update(f"{target}.{a.name}" for a in node.names)  # from pkg import module
    return found


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 and parts[0] == "npts_roll" else None


def test_every_module_lives_in_a_layer() -> None:
    loose = [p.name for p in PKG.glob("*.py") if p.name != "__init__.py"]
    assert not loose, f"modules outside the layer folders: {loose}"
    assert {n.split(".")[1] for n in _modules() if n.count(".") >= 1} == set(RANK)


def test_imports_point_down_only() -> None:
    modules = _modules()
    wrong = []
    for name, path in modules.items():
        own = _layer(name)
        if own is None:
            continue
        for target in _imports(name, path):
            other = _layer(target)
            if target in modules and other is not None and other != own and RANK[other] >= RANK[own]:
                wrong.append(f"{name} -> {target}")
    assert not wrong, "imports that point up or sideways:\n" + "\n".join(sorted(wrong))


def test_only_ros_imports_rclpy_or_ros_messages() -> None:
    wrong = []
    for name, path in _modules().items():
        if _layer(name) == "ros":
            continue
        for target in _imports(name, path):
            root = target.split(".")[0]
            if root == "rclpy" or root.endswith(("_msgs", "_interfaces")):
                wrong.append(f"{name} -> {target}")
    assert not wrong, wrong


def test_there_is_no_import_cycle() -> None:
    modules = _modules()
    graph = {n: {t for t in _imports(n, p) if t in modules and t != n and not n.startswith(t + ".")}
             for n, p in modules.items()}
    # Packages (__init__) import nothing here, so a cycle is one between modules.
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for t in sorted(graph[n]):
            if state.get(t) == 1:
                return [*stack[stack.index(t):], t]
            if t not in state and (cycle := visit(t)):
                return cycle
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(graph):
        if n not in state:
            cycle = visit(n)
            assert cycle is None, " -> ".join(cycle)


def test_modules_stay_under_the_size_limit() -> None:
    sizes = {p.relative_to(PKG).as_posix(): len(p.read_text().splitlines()) for p in PKG.rglob("*.py")}
    over = {name for name, n in sizes.items() if n > MAX_LINES}
    assert over <= OVER_LIMIT, f"over {MAX_LINES} lines: {sorted(over - OVER_LIMIT)}"
    # Split ones leave the list: it says what is still to do, no more.
    assert over >= OVER_LIMIT, f"under the limit now, drop from OVER_LIMIT: {sorted(OVER_LIMIT - over)}"


def test_importing_everything_but_ros_leaves_rclpy_out() -> None:
    names = [n for n in _modules() if _layer(n) not in (None, "ros") and not n.endswith("__main__")]
    code = "import sys\n" + "".join(f"import {m}\n" for m in names) + (
        "bad = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.') or m.endswith('_msgs.msg'))\n"
        "print(bad)\nassert not bad, bad\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_node_module_does_import_rclpy() -> None:
    # The check above would pass vacuously if the node did not use rclpy either.
    out = subprocess.run([sys.executable, "-c", "import sys, npts_roll.ros.node; assert 'rclpy' in sys.modules"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


def test_no_test_file_imports_another() -> None:
    # Shared test code lives in modules of its own (conftest.py, ros_harness.py, ...), so that a
    # test file can be read, run and changed alone.
    tests = Path(__file__).resolve().parent
    own = {p.stem for p in tests.glob("test_*.py")}
    wrong = sorted(f"{path.name} -> {target}" for path in tests.glob("*.py")
                   for target in _imports(path.stem, path) if target.split(".")[0] in own)
    assert not wrong, "test files importing test files:\n" + "\n".join(wrong)
