"""The package's layer rule and import graph, read from the source (as test_interfaces.py reads
the topic contract): every import of every module, function-level ones included.

Layers, bottom up (a folder imports only from folders at or below it): core -> devices -> bags ->
view -> ros -> tools; the top-level modules (cli) may import any. core/, devices/, bags/ and view/
are ROS-free: they never import rclpy or a ROS message package. No module imports itself back
through any chain (no cycles).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "orbital_manipulation"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE
LAYERS = ("core", "devices", "bags", "view", "ros", "tools")
ROS_FREE = ("core", "devices", "bags", "view")
#: imports that need a ROS 2 installation (rclpy and message packages)
ROS_MODULES = ("rclpy", "std_msgs", "sensor_msgs", "geometry_msgs", "visualization_msgs", "diagnostic_msgs",
               "builtin_interfaces", "rcl_interfaces", "std_srvs", "rosidl_runtime_py", "launch", "launch_ros")


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def imports_of(path: Path, name: str) -> list[tuple[int, str]]:
    """(line, imported module) for every import statement in the file, at any depth."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                up = up[: len(up) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            # `from pkg import mod` imports pkg.mod when that is a module
            out += [(node.lineno, f"{base}.{a.name}") for a in node.names] + [(node.lineno, base)]
    return out


def resolve(target: str, known: dict) -> str | None:
    """The package module an import names (the longest known prefix), or None if outside."""
    parts = target.split(".")
    for n in range(len(parts), 1, -1):
        candidate = ".".join(parts[:n])
        if candidate in known:
            return candidate
    return None


def layer(name: str) -> int:
    parts = name.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 2 and parts[1] in LAYERS else len(LAYERS)


def graph() -> tuple[dict[str, set[str]], list[str]]:
    known = modules()
    edges: dict[str, set[str]] = {m: set() for m in known}
    problems = []
    for name, path in known.items():
        for line, target in imports_of(path, name):
            top = target.split(".")[0]
            where = f"{path.relative_to(ROOT.parent)}:{line}"
            if layer(name) < len(LAYERS) and LAYERS[layer(name)] in ROS_FREE and top in ROS_MODULES:
                problems.append(f"{where}: {name} is ROS-free but imports {target}")
            if top != PACKAGE:
                continue
            dep = resolve(target, known)
            if dep is None or dep == name:
                continue
            edges[name].add(dep)
            if layer(dep) > layer(name):
                problems.append(f"{where}: {name} ({LAYERS[layer(name)]}) imports {dep} "
                                f"({LAYERS[layer(dep)] if layer(dep) < len(LAYERS) else 'top level'}), a layer above")
    return edges, problems


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_every_module_is_in_a_layer():
    stray = [m for m in modules() if m.count(".") >= 2 and m.split(".")[1] not in LAYERS]
    assert not stray, f"modules outside the layers {LAYERS}: {stray}"


def test_layer_rule_and_ros_free_layers():
    _, problems = graph()
    assert not problems, "layer violations:\n" + "\n".join(sorted(set(problems)))


def test_no_import_cycles():
    found = cycles(graph()[0])
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize("source, expected", [
    ("from orbital_manipulation.tools.report import main\n", "a layer above"),
    ("import rclpy\n", "ROS-free"),
])
def test_the_checker_sees_a_violation(tmp_path, monkeypatch, source, expected):
    """The rule can fail: a core module that imports tools/ or rclpy is reported."""
    fake = tmp_path / PACKAGE / "core"
    fake.mkdir(parents=True)
    (fake / "bad.py").write_text(source)
    (tmp_path / PACKAGE / "tools").mkdir()
    (tmp_path / PACKAGE / "tools" / "report.py").write_text("")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path / PACKAGE)
    _, problems = graph()
    assert any(expected in p for p in problems), problems


def test_the_checker_sees_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
