"""The import graph of the project's code (every .py outside tests/ and benchmarks/).

docs/DESIGN.md §1: imports flow one way, ``cli -> fusion -> replay -> hil`` and
``cli -> drivers -> hil``: ``fusion`` reads logs through ``replay`` (the report
and fuse pipelines), ``replay`` never imports ``fusion``, ``fusion`` never
imports ``drivers``, ``drivers`` never imports ``fusion``, ``hil`` imports none
of them. Besides the layers: no module imports another
module's ``_private`` names (``from X import _name``, ``X._name``), and the
modules form no import cycle — imports inside functions count too (only
``if TYPE_CHECKING:`` blocks, never executed, are left out).

Every violation is reported as ``file:line``.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP_DIRS = {"tests", "benchmarks", ".venv", "build", "dist", ".git", "seed", "docs"}
PACKAGES = ("hil", "fusion", "drivers", "replay")
#: what each layer may import of the project (top-level packages); the rest may import anything
ALLOWED = {"hil": {"hil"}, "fusion": {"hil", "fusion", "replay"}, "drivers": {"hil", "drivers"},
           "replay": {"hil", "replay"}}
APPS = {"cli", "gyrobench_pytest"}


@dataclass(frozen=True)
class Import:
    src: str  # importing module
    target: str  # imported module
    names: tuple[str, ...]  # names taken from it (from-imports)
    file: str
    line: int


def project_files(root: Path = ROOT) -> dict[str, Path]:
    """module name -> file, for the project's modules."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        rel = p.relative_to(root)
        if set(rel.parts[:-1]) & SKIP_DIRS or any(part.startswith(".") for part in rel.parts):
            continue
        if rel.parts[0] == "examples":  # user projects: their own top-level modules
            rel = Path(p.name)
            if "tests" in p.parts:
                continue
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or \
        (isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _walk(tree: ast.AST):
    """Every node, leaving out ``if TYPE_CHECKING:`` bodies."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                stack.extend(child.orelse)
                continue
            stack.append(child)


def _resolve(module: str, is_pkg: bool, level: int, name: str | None) -> str:
    if level == 0:
        return name or ""
    base = module.split(".")
    base = base if is_pkg else base[:-1]
    base = base[:len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def imports_of(module: str, path: Path, modules: set[str]) -> tuple[list[Import], list[str]]:
    """The project imports of one file, and its uses of other modules' private attributes."""
    rel = str(path.relative_to(ROOT))
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=rel)
    is_pkg = path.name == "__init__.py"
    out: list[Import] = []
    aliases: dict[str, str] = {}  # local name -> project module
    for node in _walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in modules or a.name in modules:
                    out.append(Import(module, a.name, (), rel, node.lineno))
                    if a.asname:
                        aliases[a.asname] = a.name
                    else:
                        aliases[a.name.split(".")[0]] = a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_pkg, node.level, node.module)
            if target.split(".")[0] not in {m.split(".")[0] for m in modules}:
                continue
            plain = []
            for a in node.names:
                sub = f"{target}.{a.name}"
                if sub in modules:  # `from pkg import module`
                    out.append(Import(module, sub, (), rel, node.lineno))
                    aliases[a.asname or a.name] = sub
                else:
                    plain.append(a.name)
            if plain:
                out.append(Import(module, target, tuple(plain), rel, node.lineno))
    private = []
    own = _defined_names(tree)
    imported = {(a.asname or a.name).split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                for a in n.names}
    for node in _walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("getattr", "hasattr") \
                and len(node.args) > 1 and isinstance(node.args[1], ast.Constant) \
                and isinstance(node.args[1].value, str) and _private(node.args[1].value) \
                and node.args[1].value not in own:
            private.append(f"{rel}:{node.lineno}: {node.func.id}(..., {node.args[1].value!r})")
        if isinstance(node, ast.Attribute) and _private(node.attr) and node.attr not in own \
                and _root(node) not in imported | {"self", "cls"}:
            # another class's private member on an object (``reader._f``): not defined in this file
            private.append(f"{rel}:{node.lineno}: ._{node.attr[1:]} of an object of another file")
        if isinstance(node, ast.Attribute) and _private(node.attr):
            chain, v = [], node.value
            while isinstance(v, ast.Attribute):
                chain.append(v.attr)
                v = v.value
            if isinstance(v, ast.Name) and v.id in aliases:
                owner = ".".join([aliases[v.id], *reversed(chain)])
                if owner in modules and owner != module:
                    private.append(f"{rel}:{node.lineno}: {owner}.{node.attr}")
    return out, private


def _root(node: ast.Attribute) -> str | None:
    v = node.value
    while isinstance(v, ast.Attribute):
        v = v.value
    return v.id if isinstance(v, ast.Name) else None


def _defined_names(tree: ast.AST) -> set[str]:
    """Names a file defines itself: functions, classes, assigned names and attributes."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            out.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            out.add(node.attr)
        elif isinstance(node, ast.arg):
            out.add(node.arg)
        elif isinstance(node, ast.alias):
            out.add((node.asname or node.name).split(".")[0])
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def graph(root: Path = ROOT):
    files = project_files(root)
    modules = set(files)
    edges, private_attrs = [], []
    for mod, path in files.items():
        imps, priv = imports_of(mod, path, modules)
        edges += imps
        private_attrs += priv
    return files, edges, private_attrs


def private_violations(edges: list[Import], private_attrs: list[str], modules: set[str]) -> list[str]:
    out = list(private_attrs)
    for e in edges:
        if e.target == e.src:
            continue
        for n in e.names:
            if _private(n):
                out.append(f"{e.file}:{e.line}: from {e.target} import {n}")
        # a private module of another package (replay._mcap used from cli)
        parts = e.target.split(".")
        for i, part in enumerate(parts):
            if _private(part) and not e.src.startswith(".".join(parts[:i]) + "."):
                out.append(f"{e.file}:{e.line}: import of private module {e.target}")
                break
    return sorted(set(out))


def layer_violations(edges: list[Import]) -> list[str]:
    out = []
    for e in edges:
        src_top, dst_top = e.src.split(".")[0], e.target.split(".")[0]
        if src_top in ALLOWED and dst_top not in ALLOWED[src_top] | {src_top}:
            out.append(f"{e.file}:{e.line}: {e.src} imports {e.target} ({src_top} may import "
                       f"{', '.join(sorted(ALLOWED[src_top]))})")
        elif dst_top in APPS and src_top not in APPS:
            out.append(f"{e.file}:{e.line}: {e.src} imports the application module {e.target}")
    return out


def cycles(edges: list[Import]) -> list[list[str]]:
    """Strongly connected components of more than one module (or a module importing itself)."""
    adj: dict[str, set[str]] = {}
    for e in edges:
        if e.target != e.src:
            adj.setdefault(e.src, set()).add(e.target)
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def strong(v):  # Tarjan, iterative over the successors of each node
        work = [(v, iter(sorted(adj.get(v, ()))))]
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        while work:
            node, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(adj.get(w, ())))))
                    break
                if w in on:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))

    for v in sorted(adj):
        if v not in index:
            strong(v)
    return out


def cycle_violations(edges: list[Import]) -> list[str]:
    out = []
    for comp in cycles(edges):
        members = set(comp)
        where = sorted({f"{e.file}:{e.line}: {e.src} -> {e.target}" for e in edges
                        if e.src in members and e.target in members and e.src != e.target})
        out.append(f"cycle {' <-> '.join(comp)}: " + "; ".join(where))
    return out


# ----------------------------------------------------------------------------- the checker's own tests


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return tmp_path


def _check(root: Path):
    global ROOT
    saved, ROOT = ROOT, root
    try:
        files, edges, priv = graph(root)
        return (private_violations(edges, priv, set(files)), layer_violations(edges), cycle_violations(edges))
    finally:
        ROOT = saved


def test_checker_finds_each_kind_of_violation(tmp_path):
    root = _tree(tmp_path, {
        "hil/__init__.py": "",
        "hil/a.py": "def f():\n    from hil import b\n    return b\n_secret = 1\n",
        "hil/b.py": "import hil.a\nX = hil.a._secret\n",
        "hil/c.py": "from hil.a import _secret\nfrom typing import TYPE_CHECKING\n"
                    "if TYPE_CHECKING:\n    from fusion import x\n",
        "hil/d.py": "def g():\n    import fusion.x\n",
        "fusion/__init__.py": "", "fusion/x.py": "from drivers import y\n",
        "drivers/__init__.py": "", "drivers/y.py": "from hil import a\n",
        "replay/__init__.py": "", "replay/_m.py": "", "replay/r.py": "from replay._m import *\n",
        "replay/s.py": "import fusion.x\n",
        "cli.py": "from replay._m import Z\nimport hil.a as A\nA._secret\n",
    })
    priv, layers, cyc = _check(root)
    assert priv == ["cli.py:1: import of private module replay._m", "cli.py:3: hil.a._secret",
                    "hil/b.py:2: hil.a._secret", "hil/c.py:1: from hil.a import _secret"]
    assert layers == ["fusion/x.py:1: fusion.x imports drivers.y (fusion may import fusion, hil, replay)",
                      "hil/d.py:2: hil.d imports fusion.x (hil may import hil)",
                      "replay/s.py:1: replay.s imports fusion.x (replay may import hil, replay)"]
    assert cyc == ["cycle hil.a <-> hil.b: hil/a.py:2: hil.a -> hil.b; hil/b.py:1: hil.b -> hil.a"]


def test_checker_accepts_a_clean_tree(tmp_path):
    root = _tree(tmp_path, {
        "hil/__init__.py": "", "hil/a.py": "__all__ = []\nimport os\nos._exit\n",
        "hil/b.py": "from hil.a import __all__\nfrom hil import a\na.__name__\n",
        "fusion/__init__.py": "", "fusion/x.py": "from hil.b import *\nfrom fusion import _local\n",
        "fusion/_local.py": "",
        "cli.py": "import fusion.x, drivers\n",
    })
    assert _check(root) == ([], [], [])


# ----------------------------------------------------------------------------- the project


@pytest.fixture(scope="module")
def project():
    files, edges, priv = graph()
    return files, edges, priv


def test_the_graph_covers_the_packages(project):
    files, edges, _ = project
    assert {"cli", "hil.recorder", "fusion.ekf", "drivers.i2c", "replay.reader"} <= set(files)
    assert any(e.src == "cli" and e.target.startswith("hil") for e in edges)


def test_no_private_imports_across_files(project):
    files, edges, priv = project
    bad = private_violations(edges, priv, set(files))
    assert not bad, "imports of another module's private names:\n" + "\n".join(bad)


def test_layers(project):
    bad = layer_violations(project[1])
    assert not bad, "imports against the layers (DESIGN.md §1):\n" + "\n".join(bad)


def test_no_import_cycles(project):
    bad = cycle_violations(project[1])
    assert not bad, "import cycles:\n" + "\n".join(bad)


def _design_map() -> dict[str, set[str]]:
    """docs/DESIGN.md §1's module table: module path -> the packages it may import."""
    import re

    text = (ROOT / "docs" / "DESIGN.md").read_text()
    out = {}
    for m in re.finditer(r"^\| `([^`]+)` \| .* \| ([^|]+) \|$", text, re.M):
        may = m[2].strip()
        out[m[1]] = set() if may == "—" else {"*"} if may == "all packages" else {p.strip() for p in may.split(",")}
    return out


def test_the_design_map_is_the_tree(project):
    files, edges, _ = project
    table = _design_map()
    modules = {str(p.relative_to(ROOT)) for name, p in files.items()
               if p.name != "__init__.py" and not str(p.relative_to(ROOT)).startswith("examples/")}
    listed = {m for m in table if m.endswith(".py")}
    assert modules - listed == set(), "modules missing from docs/DESIGN.md §1"
    assert listed - modules == set(), "docs/DESIGN.md §1 names modules that do not exist"
    bad = []
    for e in edges:
        path = e.file
        may = table.get(path)
        top = e.target.split(".")[0]
        if may is None or "*" in may or top not in PACKAGES:
            continue
        if top not in may:
            bad.append(f"{path}:{e.line}: imports {e.target}; docs/DESIGN.md says it may import {', '.join(sorted(may)) or 'nothing of the project'}")
    assert not bad, "\n".join(bad)


def test_the_cli_is_thin():
    """cli.py holds option parsing, one call into the library and printing per
    command (issue 14): at most 400 lines, and no command body longer than 30
    lines — a longer one is pipeline logic that belongs in a library module."""
    text = (ROOT / "cli.py").read_text()
    assert len(text.splitlines()) <= 400
    bodies = {node.name: node.end_lineno - node.body[0].lineno + 1
              for node in ast.walk(ast.parse(text)) if isinstance(node, ast.FunctionDef)}
    assert bodies and max(bodies.values()) <= 30, sorted(bodies.items(), key=lambda kv: kv[1])[-3:]
