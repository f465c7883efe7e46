"""The project's import graph, read from the source (every import statement, those inside
functions too), and the rules of ARCHITECTURE.md checked on it.

    python tests/support/imports.py        # prints cycles, private imports, layer breaks

Nothing is imported or run: each ``.py`` file of the code folders is parsed with ``ast``.
A file ``<folder>/<a>/<b>.py`` is the module ``sinelab.<folder>.<a>.<b>`` (the
``package-dir`` mapping of pyproject.toml); ``__init__.py`` is its package.
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: the code folders, installed as sinelab.<folder>
FOLDERS = ("data", "instruments", "identify", "sweep")

#: the layers, by module prefix (longest prefix wins), and what each may import
#: (by layer name); a module may always import its own layer
LAYERS = {
    "sinelab.data": "data",
    "sinelab.instruments": "instruments",
    "sinelab.identify": "identify",
    "sinelab.sweep": "sweep",
    "sinelab.sweep.campaign": "campaign",
    "sinelab.sweep.workflows": "workflows",
    "sinelab.sweep.cli": "cli",
}
MAY_IMPORT = {
    "data": set(),
    "instruments": {"data"},
    "identify": {"instruments", "data"},
    "sweep": {"instruments", "data"},
    "campaign": {"sweep", "instruments", "data"},
    "workflows": {"campaign", "sweep", "identify", "instruments", "data"},
    "cli": {"workflows", "campaign", "sweep", "identify", "instruments", "data"},
}


@dataclass
class Graph:
    modules: dict[str, Path] = field(default_factory=dict)
    #: module -> {imported module: [line numbers]}
    edges: dict[str, dict[str, list[int]]] = field(default_factory=dict)
    #: (module, line, text) of every private name taken from another module
    private: list[tuple[str, int, str]] = field(default_factory=list)


def module_name(path: Path, root: Path = ROOT) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["sinelab", *parts])


def is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def code_files(root: Path = ROOT, folders=FOLDERS) -> list[Path]:
    out = []
    for folder in folders:
        out += [p for p in sorted((root / folder).rglob("*.py")) if "__pycache__" not in p.parts]
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def subpackage(module: str, modules: dict[str, Path]) -> str:
    """The package a module belongs to (itself, for a package)."""
    if is_package(modules[module]):
        return module
    return module.rsplit(".", 1)[0]


def read_graph(root: Path = ROOT, folders=FOLDERS) -> Graph:
    """The graph of the code folders ``folders`` under ``root`` (the project's, by default)."""
    g = Graph()
    files = code_files(root, folders)
    for p in files:
        g.modules[module_name(p, root)] = p
    for p in files:
        mod = module_name(p, root)
        pkg = mod if is_package(p) else mod.rsplit(".", 1)[0]
        tree = ast.parse(p.read_text(encoding="utf-8"), filename=str(p))
        edges = g.edges.setdefault(mod, {})
        # names bound to project modules in this file, for `mod._name` attribute access
        bound: dict[str, str] = {}

        def add(target: str, line: int) -> str | None:
            # the longest prefix that is a project module
            parts = target.split(".")
            while parts:
                t = ".".join(parts)
                if t in g.modules:
                    if t != mod:
                        edges.setdefault(t, []).append(line)
                    return t
                parts.pop()
            return None

        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("sinelab."):
                        t = add(a.name, node.lineno)
                        if t and a.asname:
                            bound[a.asname] = t
                        if any(_private(x) for x in a.name.split(".")[2:]):
                            g.private.append((mod, node.lineno, f"import {a.name}"))
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")
                    if node.level > 1:
                        base = base[:-(node.level - 1)]
                    src = ".".join(base + ([node.module] if node.module else []))
                elif node.module and node.module.startswith("sinelab"):
                    src = node.module
                else:
                    continue
                for a in node.names:
                    sub = f"{src}.{a.name}"
                    if sub in g.modules:       # `from pkg import module`
                        t = add(sub, node.lineno)
                        bound[a.asname or a.name] = sub
                        target_mod, name = sub, None
                    else:
                        t = add(src, node.lineno)
                        target_mod, name = t, a.name
                    if t is None:
                        continue
                    # a private name taken from another module
                    if name is not None and _private(name) and t != mod:
                        g.private.append((mod, node.lineno,
                                          f"from {src} import {name}"))
                    # a private module used outside its own subpackage
                    leaf = t.rsplit(".", 1)[1]
                    if _private(leaf) and subpackage(t, g.modules) != pkg:
                        g.private.append((mod, node.lineno, f"{t} (private module)"))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in bound and _private(node.attr)):
                g.private.append((mod, node.lineno, f"{node.value.id}.{node.attr}"))
    return g


def cycles(g: Graph) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]
    sys.setrecursionlimit(10000)

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.edges.get(v, {}):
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

    for v in sorted(g.modules):
        if v not in index:
            visit(v)
    return out


def layer_of(module: str) -> str:
    best = ""
    for prefix in LAYERS:
        if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > len(best):
            best = prefix
    return LAYERS[best]


def layer_breaks(g: Graph) -> list[tuple[str, str, int]]:
    out = []
    for mod, targets in sorted(g.edges.items()):
        a = layer_of(mod)
        for t, lines in sorted(targets.items()):
            b = layer_of(t)
            if b != a and b not in MAY_IMPORT[a]:
                out.append((mod, t, lines[0]))
    return out


def main() -> int:
    g = read_graph()
    cyc, priv, brk = cycles(g), g.private, layer_breaks(g)
    print(f"{len(g.modules)} modules, "
          f"{sum(len(v) for v in g.edges.values())} module-to-module imports")
    print(f"cycles: {len(cyc)}")
    for c in cyc:
        print("  " + " <-> ".join(c))
    print(f"private names across modules: {len(priv)}")
    for m, line, text in priv:
        print(f"  {m}:{line}: {text}")
    print(f"imports against the layers: {len(brk)}")
    for m, t, line in brk:
        print(f"  {m}:{line} -> {t}  ({layer_of(m)} may not import {layer_of(t)})")
    return 1 if (cyc or priv or brk) else 0


if __name__ == "__main__":
    raise SystemExit(main())
