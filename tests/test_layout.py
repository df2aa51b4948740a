"""The layout is the pipeline: every package imports only from the layers below it, and no module
takes part in an import cycle (function-level imports included; ``if TYPE_CHECKING:`` blocks,
which never run, excluded)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("av_clpf", "gridworld")

LAYERS = (
    # The registration that ``import av_clpf`` runs, and the leaf modules every layer may use.
    (
        "av_clpf",
        "av_clpf.envs",
        "av_clpf.errors",
        "av_clpf.progress",
        "av_clpf.files",
        "av_clpf.scenarios",
        "av_clpf.video",
    ),
    ("av_clpf.core",),
    ("gridworld", "av_clpf.road"),
    ("av_clpf.worlds",),
    ("av_clpf.envs.box_pushing",),
    ("av_clpf.experiments",),
    ("av_clpf.supervise",),
    ("av_clpf.commands",),
    ("av_clpf.cli", "av_clpf.__main__"),
)
"""Bottom to top. A module belongs to the longest prefix listed; a package's own ``__init__``
counts as the package."""
DOMAIN_LAYER = 2
"""The two domains implement one contract side by side and never import each other."""


def module_names() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def imports(source: str, name: str, is_package: bool, known: dict[str, Path]) -> set[str]:
    """The modules of this project that module ``name`` (its ``source``) imports when it runs."""
    tree = ast.parse(source, name)
    package = name if is_package else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: up from the module's package
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, base] if base else parts)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if sub in known else base)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return {m for m in found if m in known and m != name}


def layer_of(name: str) -> tuple[int, str]:
    """(layer index, the listed prefix the module belongs to)."""
    best = None
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            if name == prefix or name.startswith(prefix + "."):
                if best is None or len(prefix) > len(best[1]):
                    best = (i, prefix)
    assert best is not None, f"{name} is in no layer of tests/test_layout.py"
    return best


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    known = module_names()
    return {
        name: imports(path.read_text(), name, path.name == "__init__.py", known)
        for name, path in known.items()
    }


def test_every_module_imports_only_from_below(graph):
    wrong = []
    for name, deps in graph.items():
        layer, prefix = layer_of(name)
        for dep in deps:
            dep_layer, dep_prefix = layer_of(dep)
            if dep_layer > layer or (layer == DOMAIN_LAYER == dep_layer and dep_prefix != prefix):
                wrong.append(f"{name} (layer {layer}) imports {dep} (layer {dep_layer})")
    assert not wrong, "\n".join(wrong)


def test_no_import_cycles(graph):
    # Tarjan's strongly connected components: any component with more than one module is a cycle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    assert not cycles, cycles


def test_the_checker_sees_function_level_imports_and_cycles():
    """The check above can fail: a cycle hidden in a function-level import is found."""
    known = {"p.a": Path("a"), "p.b": Path("b"), "p.c": Path("c")}
    src = {
        "p.a": "def f():\n    from p.b import g\n",
        "p.b": "from p import a\nif TYPE_CHECKING:\n    from p.c import C\n",
        "p.c": "from . import a\n",
    }
    deps = {name: imports(text, name, False, known) for name, text in src.items()}
    assert deps == {"p.a": {"p.b"}, "p.b": {"p.a"}, "p.c": {"p.a"}}


def test_every_package_init_says_what_it_holds_and_may_import():
    for path in sorted(p for package in PACKAGES for p in (ROOT / package).rglob("__init__.py")):
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        assert len(doc.splitlines()) >= 3, f"{path}: no docstring that says what the package holds"
        assert "import" in doc.lower(), f"{path}: the docstring does not say what the package may import"


def test_import_av_clpf_registers_the_ids_and_imports_nothing_heavy():
    code = (
        "import sys, av_clpf, gymnasium\n"
        "heavy = ('torch', 'numba', 'scipy', 'highway_env', 'sumolib', 'libsumo', 'pygame', 'matplotlib',"
        " 'gridworld', 'av_clpf.core', 'av_clpf.supervise')\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
        "print(gymnasium.make('av_clpf/BoxPushing-v0', map='test1').reset(seed=1)[0])\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    loaded, state = p.stdout.strip().splitlines()
    assert loaded == "[]" and int(state) >= 0


def test_the_docs_index_links_every_page_of_the_nav():
    lines = (ROOT / "mkdocs.yml").read_text().split("\nnav:\n", 1)[1].splitlines()
    nav = lines[: next(i for i, x in enumerate(lines) if not x.startswith("  "))]
    pages = [line.rsplit(":", 1)[1].strip() for line in nav]
    assert "index.md" in pages and len(pages) > 5
    index = (ROOT / "docs" / "index.md").read_text()
    missing = [p for p in pages if p != "index.md" and f"]({p})" not in index]
    assert not missing, f"docs/index.md does not link {missing}"
