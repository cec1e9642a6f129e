"""The package's shape, read from its sources: no import circles, no oversized files.

The import graph has one node per module of edgs/ (a package is its __init__.py) and an edge A -> B for
every `import edgs.B`, `from edgs.B import name` and relative import written in A, at module level or
inside a function, class or `try` (a function-level import that closes a circle is still a circle; only
imports under `if TYPE_CHECKING:` are left out, since they never run). `from P import x` points at the
module P.x when x is a submodule of the package P, else at P. The parents that Python imports on the way
(edgs, edgs.scene, ...) are not edges: only what a file names is.
"""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "edgs"
MAX_LINES = 420  # "under ~400 lines" with a small margin
LINE_LIMIT_EXEMPT = ("render/csrc",)  # the C++ kernels


def module_files(package_dir: Path = PACKAGE_DIR) -> dict[str, Path]:
    """Dotted module name -> source file, for every .py under `package_dir` (packages as their __init__)."""
    root = package_dir.parent
    modules = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


def _is_type_checking_block(node: ast.AST) -> bool:
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and (
        (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
        or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"))


def _import_nodes(tree: ast.AST):
    """Every Import / ImportFrom node of the tree, at any depth, except under `if TYPE_CHECKING:`."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        children = list(ast.iter_child_nodes(node))
        if _is_type_checking_block(node):
            children = node.orelse  # the `else:` branch runs
        stack.extend(children)


def _base_of_import_from(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute dotted name `from ... import` reads from (relative levels resolved)."""
    if node.level == 0:
        return node.module or ""
    package = module.split(".") if is_package else module.split(".")[:-1]
    base = package[: len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The edgs modules that `module` (source `path`) imports."""
    is_package = path.name == "__init__.py"
    targets = set()
    for node in _import_nodes(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
            continue
        base = _base_of_import_from(node, module, is_package)
        for alias in node.names:
            submodule = f"{base}.{alias.name}"
            targets.add(submodule if submodule in modules else base)
    return {t for t in targets if t in modules and t != module}


def import_graph(package_dir: Path = PACKAGE_DIR) -> dict[str, set[str]]:
    """Module -> the set of edgs modules it imports."""
    modules = module_files(package_dir)
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def circular_components(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (or a self-loop), each sorted: every
    module of one imports, through the others, itself (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []

    def connect(start: str) -> None:
        # iterative Tarjan: (node, iterator over its successors)
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, successors = work[-1]
            advanced = False
            for nxt in successors:
                if nxt not in index:
                    index[nxt] = low[nxt] = len(index)
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph.get(nxt, ())))))
                    advanced = True
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                components.append(sorted(component))

    for name in sorted(graph):
        if name not in index:
            connect(name)
    return sorted(c for c in components if len(c) > 1 or c[0] in graph.get(c[0], ()))


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle per circular component, as the module path [a, b, ..., a]: the shortest one through
    the component's first module (breadth-first search, sorted, so the output is stable)."""
    return [_shortest_cycle(graph, c[0], set(c)) for c in circular_components(graph)]


def _shortest_cycle(graph: dict[str, set[str]], start: str, members: set[str]) -> list[str]:
    parent: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for nxt in sorted(graph.get(node, ())):
                if nxt not in members:
                    continue
                if nxt == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(parent[path[-1]])
                    return [start] + path[::-1][1:] + [start] if len(path) > 1 else [start, start]
                if nxt not in parent:
                    parent[nxt] = node
                    following.append(nxt)
        frontier = following
    raise AssertionError(f"no circle through {start}")  # pragma: no cover - a component has one


def oversized_files(package_dir: Path = PACKAGE_DIR, limit: int = MAX_LINES) -> dict[str, int]:
    """Source files under `package_dir` (outside the exempt folders) with more than `limit` lines."""
    out = {}
    for path in sorted(package_dir.rglob("*")):
        rel = path.relative_to(package_dir).as_posix()
        if not path.is_file() or path.suffix != ".py" or any(rel.startswith(e) for e in LINE_LIMIT_EXEMPT):
            continue
        lines = len(path.read_text().splitlines())
        if lines > limit:
            out[f"edgs/{rel}"] = lines
    return out


# -- the guards -------------------------------------------------------------------------------------
def test_the_package_has_no_import_circles():
    graph = import_graph()
    lines = []
    for component, cycle in zip(circular_components(graph), find_cycles(graph)):
        lines.append("  " + " -> ".join(cycle))
        if len(component) > len(cycle) - 1:  # more circles among these modules
            lines.append(f"    (one of the circles among {', '.join(component)})")
    assert not lines, "import circles:\n" + "\n".join(lines)


def test_no_file_in_the_package_is_over_the_line_limit():
    big = oversized_files()
    assert not big, f"files over {MAX_LINES} lines:\n" + "\n".join(f"  {p}: {n}" for p, n in big.items())


# -- the graph builder itself (on a small package written here) --------------------------------------
def _write_package(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / "edgs" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root / "edgs"


def test_graph_reads_every_import_form(tmp_path):
    package = _write_package(tmp_path, {
        "__init__.py": "",
        "a.py": "import edgs.b\n",
        "b.py": "def f():\n    from edgs.c import thing\n",
        "c.py": "try:\n    from . import d\nexcept ImportError:\n    pass\nthing = 1\n",
        "d.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import edgs.a\n",
        "sub/__init__.py": "from .e import x\n",
        "sub/e.py": "from ..c import thing\nfrom edgs.sub import x\nx = 1\n",
        "sub/f.py": "from edgs import sub\nfrom edgs.sub import e\nimport numpy\n",
    })
    graph = import_graph(package)
    assert graph["edgs.a"] == {"edgs.b"}
    assert graph["edgs.b"] == {"edgs.c"}  # inside a function
    assert graph["edgs.c"] == {"edgs.d"}  # relative, inside try
    assert graph["edgs.d"] == set()  # TYPE_CHECKING only
    assert graph["edgs.sub"] == {"edgs.sub.e"}
    assert graph["edgs.sub.e"] == {"edgs.c", "edgs.sub"}  # a name of the package -> its __init__
    assert graph["edgs.sub.f"] == {"edgs.sub", "edgs.sub.e"}  # a submodule -> the submodule
    assert find_cycles(graph) == [["edgs.sub", "edgs.sub.e", "edgs.sub"]]


def test_a_function_level_import_that_closes_a_circle_is_found(tmp_path):
    package = _write_package(tmp_path, {
        "__init__.py": "",
        "a.py": "from edgs.b import g\n",
        "b.py": "from edgs.c import h\ng = 1\n",
        "c.py": "def h():\n    from edgs.a import nothing\n",
        "d.py": "import edgs.a\n",
    })
    assert find_cycles(import_graph(package)) == [["edgs.a", "edgs.b", "edgs.c", "edgs.a"]]


def test_oversized_files_skips_the_kernels(tmp_path):
    package = _write_package(tmp_path, {"__init__.py": "", "big.py": "x = 1\n" * 421, "ok.py": "x = 1\n" * 420,
                                        "render/csrc/gen.py": "x = 1\n" * 900})
    assert oversized_files(package) == {"edgs/big.py": 421}


def test_every_module_of_a_larger_circle_is_named(tmp_path):
    package = _write_package(tmp_path, {
        "__init__.py": "", "a.py": "import edgs.b\nimport edgs.c\n", "b.py": "import edgs.a\n",
        "c.py": "def f():\n    import edgs.d\n", "d.py": "import edgs.a\n", "e.py": "import edgs.e\n"})
    graph = import_graph(package)
    assert graph["edgs.e"] == set()  # a module importing itself is no edge
    assert circular_components(graph) == [["edgs.a", "edgs.b", "edgs.c", "edgs.d"]]
    assert find_cycles(graph) == [["edgs.a", "edgs.b", "edgs.a"]]
