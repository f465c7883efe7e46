"""The house rules of ARCHITECTURE.md, enforced on the code as it stands: no import cycles
(imports inside functions count), no private name taken across modules, no import against
the layers; and every ``sinelab.*`` name the README shows imports from its documented path.

The checker itself (tests/support/imports.py) is tested first on a small tree written here,
whose cycles, private imports and layer breaks are known."""

from __future__ import annotations

import importlib
import re
import textwrap
from pathlib import Path

import pytest

import imports

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------
# the checker, on a tree whose faults are known
# --------------------------------------------------------------------------------------

def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        p = tmp_path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))
    return tmp_path


def test_checker_finds_known_faults(tmp_path):
    root = _tree(tmp_path, {
        "data/__init__.py": "",
        "data/a.py": "from sinelab.data.b import thing\n",
        # the cycle closes inside a function: it still counts
        "data/b.py": "thing = 1\ndef f():\n    from sinelab.data import a\n",
        "data/c.py": "from .b import _hidden, thing\n",
        "data/d.py": "import sinelab.data.b as bee\nx = bee._secret\n",
        "instruments/__init__.py": "",
        "instruments/_impl.py": "value = 1\n",
        "instruments/ok.py": "from ._impl import value\nfrom sinelab.data.b import thing\n",
        "sweep/__init__.py": "",
        "sweep/core.py": "from sinelab.instruments._impl import value\n",
        "identify/__init__.py": "",
        "identify/bad.py": "def g():\n    from sinelab.sweep.core import value\n",
        "data/up.py": "from sinelab.instruments.ok import value\n",
    })
    g = imports.read_graph(root, ("data", "instruments", "identify", "sweep"))
    assert imports.cycles(g) == [["sinelab.data.a", "sinelab.data.b"]]
    found = sorted((m, text) for m, _, text in g.private)
    assert found == [
        ("sinelab.data.c", "from sinelab.data.b import _hidden"),
        ("sinelab.data.d", "bee._secret"),
        ("sinelab.sweep.core", "sinelab.instruments._impl (private module)"),
    ]
    breaks = sorted((m, t) for m, t, _ in imports.layer_breaks(g))
    assert breaks == [("sinelab.data.up", "sinelab.instruments.ok"),
                      ("sinelab.identify.bad", "sinelab.sweep.core")]


# --------------------------------------------------------------------------------------
# the rules, on the project
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def graph():
    return imports.read_graph()


def test_the_graph_is_read(graph):
    # a floor under the reading: the engine imports the demodulator and the plans
    assert len(graph.modules) > 60
    assert "sinelab.sweep.demod" in graph.edges["sinelab.sweep.scheduler"]
    assert "sinelab.sweep.plan" in graph.edges["sinelab.sweep.scheduler"]


def test_no_import_cycles(graph):
    assert imports.cycles(graph) == []


def test_no_private_names_across_modules(graph):
    assert [f"{m}:{line}: {t}" for m, line, t in graph.private] == []


def test_no_imports_against_the_layers(graph):
    assert [f"{m}:{line} -> {t}" for m, t, line in imports.layer_breaks(graph)] == []


def test_only_the_report_and_the_cli_import_matplotlib_and_click():
    allowed = {"matplotlib": ("sinelab.identify.report", "sinelab.sweep.cli"),
               "click": ("sinelab.sweep.cli",)}
    bad = []
    for p in imports.code_files():
        mod = imports.module_name(p)
        for lib, ok in allowed.items():
            if re.search(rf"^\s*(import|from) {lib}\b", p.read_text(), flags=re.M) and \
                    not any(mod == o or mod.startswith(o + ".") for o in ok):
                bad.append(f"{mod} imports {lib}")
    assert bad == []


# --------------------------------------------------------------------------------------
# the README's names
# --------------------------------------------------------------------------------------

def _readme_names() -> list[str]:
    text = (ROOT / "README.md").read_text()
    names = set(re.findall(r"\bsinelab(?:\.[A-Za-z_][A-Za-z0-9_]*)+", text))
    for mod, items in re.findall(r"^from (sinelab[\w.]*) import ([\w, ]+)$", text, flags=re.M):
        names |= {f"{mod}.{n.strip()}" for n in items.split(",")}
    return sorted(names)


def _resolve(dotted: str):
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


def test_every_name_the_readme_shows_imports():
    names = _readme_names()
    assert len(names) >= 10        # the README does show its API
    missing = []
    for n in names:
        try:
            _resolve(n)
        except (ImportError, AttributeError) as exc:
            missing.append(f"{n}: {exc}")
    assert missing == []


def test_every_code_package_is_listed_for_the_wheel():
    """A non-editable install ships only the packages pyproject.toml lists: every folder
    with an ``__init__.py`` under the code folders (and every data folder of TOML files)
    must be there, or a wheel install would miss it while the editable one works."""
    import tomllib

    root = Path(__file__).resolve().parents[1]
    cfg = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    found = set()
    for name, folder in cfg["package-dir"].items():
        for init in (root / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(root / folder).parts
            found.add(".".join((name, *rel)))
    assert found <= listed, f"not listed in pyproject.toml packages: {sorted(found - listed)}"
    assert listed <= found | {p for p in listed if (root / p.replace("sinelab.", "").replace(
        ".", "/")).is_dir()}, sorted(listed - found)
