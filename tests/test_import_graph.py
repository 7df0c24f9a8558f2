"""The import graph of `companion/`, `sim_bridge/` and `gcs/`, read statically (every import, in functions too).

No cycles anywhere, and the drone's path (`trackjam companion`, `trackjam plan`, the companion
service, and what they import) never reaches the simulation or the console. Imports under
`if TYPE_CHECKING:` are annotations only and do not count. Modules loaded from a string
(`importlib.import_module`, the CLI's subcommand table) are not edges: they load only when
their command runs.
"""
from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("companion", "sim_bridge", "gcs")
DRONE_PATH = ("companion.cli.main", "companion.cli.companion_cmd", "companion.cli.plan_cmd", "companion.service")
NOT_ON_THE_DRONE = ("sim_bridge", "gcs")


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement, at any depth, except in the body of `if TYPE_CHECKING:`."""
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))


def _edges(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    if "." in name:
        out.add(name.rsplit(".", 1)[0])  # importing a module runs its package first
    for node in _imports(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        for t in targets:
            while t and t not in modules:  # `import a.b.c` of a non-module attribute: its module
                t = t.rsplit(".", 1)[0] if "." in t else ""
            if t and t != name:
                out.add(t)
    return out


def import_graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _edges(name, path, modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter; counter += 1
        stack.append(root); on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter; counter += 1
                    stack.append(w); on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop(); on.discard(w); comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def _reachable(graph: dict[str, set[str]], roots: tuple[str, ...]) -> dict[str, str]:
    """Every module reachable from `roots`, each with the module that first imports it."""
    seen = {r: "" for r in roots}
    todo = list(roots)
    while todo:
        v = todo.pop()
        for w in sorted(graph[v]):
            if w not in seen:
                seen[w] = v
                todo.append(w)
    return seen


def test_the_graph_is_read() -> None:
    graph = import_graph()
    assert "companion.core.planning.p3" in graph["companion.core.planning.p2"]
    assert "companion.core.planning.dispatch" in graph["companion.core.planning.p3"]
    assert all(r in graph for r in DRONE_PATH)


def test_cycle_finder_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles() -> None:
    cycles = _cycles(import_graph())
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_drone_path_imports_no_simulation_or_console() -> None:
    graph = import_graph()
    seen = _reachable(graph, DRONE_PATH)
    bad = sorted(m for m in seen if m.split(".")[0] in NOT_ON_THE_DRONE)

    def chain(m: str) -> str:
        path = [m]
        while seen[path[-1]]:
            path.append(seen[path[-1]])
        return " <- ".join(path)

    assert not bad, "the drone's path imports: " + "; ".join(chain(m) for m in bad)


def test_the_cli_loads_only_the_command_it_runs(tmp_path: Path) -> None:
    """At run time too (the subcommand table loads modules by name): `trackjam --help`, `trackjam plan`
    and `trackjam companion` leave no simulation, bench or console module in `sys.modules`."""
    import subprocess
    import sys

    probe = (
        "import sys, contextlib, io\n"
        "from companion.cli.main import main\n"
        "for argv in (['--help'], ['plan', sys.argv[1]], ['companion', '--config', sys.argv[2]]):\n"
        "    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):\n"
        "        try:\n"
        "            main(argv)\n"
        "        except SystemExit:\n"
        "            pass\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('sim_bridge', 'gcs')"
        " or m.startswith('companion.bench')))\n"
    )
    instance = ROOT / "config" / "examples" / "p3_three_agents.json"
    out = subprocess.run([sys.executable, "-c", probe, str(instance), str(tmp_path / "missing.toml")],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
