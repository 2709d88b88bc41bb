"""The rules the tree must show, checked on the source with ``ast`` (every import counts: module level,
inside functions and under ``TYPE_CHECKING``):

- no import cycle between modules, and none between the packages of ``trackref3d`` (the layers);
- every package imports only packages of earlier rows of :data:`LAYERS` (the layer order);
- ``trackref3d.synth`` (the SynthRef benchmark) is imported only by itself, ``eval``, the CLI and the demo;
- no name starting with ``_`` is imported from another module.

Each check also runs on a small tree made to break it, so none of them can pass vacuously.
"""

from __future__ import annotations

import ast
import collections
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("trackref3d", "services")
#: Who may import the benchmark: the benchmark itself, the evaluation on its scenes, the command line, the demo.
MAY_IMPORT_SYNTH = ("trackref3d.synth", "trackref3d.eval", "trackref3d.cli", "trackref3d.demo", "trackref3d.demo_report")
#: The layer order, lowest first: a package imports only itself and the packages of earlier rows (so
#: the packages of one row do not import each other). A package is what :func:`layer_of` names:
#: ``trackref3d.X...`` is ``X`` (``trackref3d/rle.py`` too), the root package's own ``__init__`` is
#: ``trackref3d``, and ``services...`` is ``services``. Imports inside functions and under
#: ``TYPE_CHECKING`` count like the others: a type-only import is still a dependency of the design,
#: and the lazy packages (``tracking``, ``synth``) name their modules only there.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors",),
    ("trackref3d",),
    ("storage", "rle", "versions", "plugins", "liveness", "lazy", "language", "options"),
    ("scene",),
    ("perception", "render"),
    ("tracking", "fit"),
    ("consensus", "dataset", "eval"),
    ("field",),
    ("pipeline", "synth"),
    ("demo_report",),
    ("demo",),
    ("services",),
    ("cli",),
)


def modules(root: Path, packages=PACKAGES) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of ``packages`` under ``root``."""
    out = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            name = ".".join(path.relative_to(root).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


def imports(mods: dict[str, Path]) -> dict[str, list[tuple[str, str | None, int]]]:
    """Per module, what it imports from the tree: (target module, imported name or None, line)."""

    def resolve(name: str) -> str | None:
        parts = name.split(".")
        while parts:
            if ".".join(parts) in mods:
                return ".".join(parts)
            parts.pop()
        return None

    out: dict[str, list[tuple[str, str | None, int]]] = {}
    for mod, path in mods.items():
        found: list[tuple[str, str | None, int]] = []
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found += [(t, None, node.lineno) for a in node.names if (t := resolve(a.name))]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([node.module] if node.module else []))
                for a in node.names:
                    sub = resolve(f"{base}.{a.name}")
                    if sub == f"{base}.{a.name}":  # `from pkg import module`
                        found.append((sub, None, node.lineno))
                    elif t := resolve(base):
                        found.append((t, a.name, node.lineno))
        out[mod] = [f for f in found if f[0] != mod]
    return out


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def layer(module: str) -> str:
    """The package a module belongs to as a layer: ``trackref3d.render.cached`` -> ``trackref3d.render``."""
    parts = module.split(".")
    return ".".join(parts[:2])


def layer_of(module: str) -> str:
    """The entry of :data:`LAYERS` a module belongs to: ``trackref3d.render.cached`` -> ``render``,
    ``trackref3d.rle`` -> ``rle``, ``trackref3d`` -> ``trackref3d``, ``services.routes.jobs`` -> ``services``."""
    parts = module.split(".")
    if parts[0] == "trackref3d" and len(parts) > 1:
        return parts[1]
    return parts[0]


def order_problems(root: Path, packages=PACKAGES, layers=LAYERS) -> list[str]:
    """Every import of a package of the same or a later row of ``layers``, and every package that has
    no row, each naming the importing file and line, the imported package and the order."""
    row = {name: i for i, names in enumerate(layers) for name in names}
    order = "; ".join(", ".join(names) for names in layers)
    mods = modules(root, packages)
    out = [
        f"{mods[m].relative_to(root)}: package {layer_of(m)!r} has no row in LAYERS (the layer order: {order})"
        for m in mods
        if layer_of(m) not in row
    ]
    for m, found in imports(mods).items():
        src = layer_of(m)
        for target, _, line in found:
            dst = layer_of(target)
            if src == dst or src not in row or dst not in row or row[dst] < row[src]:
                continue
            where = "the same row as" if row[dst] == row[src] else "a later row than"
            out.append(
                f"{mods[m].relative_to(root)}:{line}: {src!r} imports {dst!r} ({target}), on {where} {src!r};"
                f" a package imports only packages of earlier rows (the layer order: {order})"
            )
    return list(dict.fromkeys(out))


def problems(root: Path, packages=PACKAGES) -> list[str]:
    mods = modules(root, packages)
    graph = imports(mods)
    out = []
    edges = {m: {t for t, _, _ in found} for m, found in graph.items()}
    out += [f"import cycle between modules: {' <-> '.join(c)}" for c in cycles(edges)]
    layers: dict[str, set[str]] = collections.defaultdict(set)
    for m, targets in edges.items():
        for t in targets:
            if layer(t) != layer(m) and t != "trackref3d" and layer(m) != "trackref3d":
                layers[layer(m)].add(layer(t))
    out += [f"import cycle between packages: {' <-> '.join(c)}" for c in cycles(layers)]
    for m, found in graph.items():
        for target, name, line in found:
            where = f"{mods[m].relative_to(root)}:{line}"
            if layer(target) == "trackref3d.synth" and not m.startswith(MAY_IMPORT_SYNTH):
                out.append(f"{where}: {m} imports the benchmark ({target})")
            if name is not None and name.startswith("_") and not name.startswith("__"):
                out.append(f"{where}: {m} imports the private name {name} from {target}")
    return list(dict.fromkeys(out))


def test_the_tree_keeps_its_import_rules():
    found = problems(ROOT)
    assert not found, "\n".join(found)


def test_the_packages_keep_the_layer_order():
    found = order_problems(ROOT)
    assert not found, "\n".join(found)


def test_the_development_guide_shows_the_layer_order():
    order = "; ".join(", ".join(names) for names in LAYERS)
    lines = (ROOT / "docs" / "development.md").read_text().splitlines()
    assert order in lines, f"docs/development.md does not show the layer order of LAYERS on a line of its own: {order}"


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return tmp_path


@pytest.mark.parametrize(
    ("files", "words"),
    [
        (
            {
                "trackref3d/__init__.py": "",
                "trackref3d/a.py": "def f():\n    from trackref3d import b\n",
                "trackref3d/b.py": "import trackref3d.a\n",
            },
            "import cycle between modules",
        ),
        (
            {
                "trackref3d/__init__.py": "",
                "trackref3d/p/__init__.py": "",
                "trackref3d/q/__init__.py": "",
                "trackref3d/p/x.py": "from trackref3d.q.y import g\n",
                "trackref3d/q/y.py": "g = 1\n",
                "trackref3d/q/z.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from trackref3d.p import x\n",
            },
            "import cycle between packages",
        ),
        (
            {
                "trackref3d/__init__.py": "",
                "trackref3d/synth/__init__.py": "",
                "trackref3d/perception/__init__.py": "",
                "trackref3d/perception/registry.py": "def load():\n    from trackref3d.synth import simulated\n",
                "trackref3d/synth/simulated.py": "",
            },
            "imports the benchmark",
        ),
        (
            {
                "trackref3d/__init__.py": "",
                "trackref3d/a.py": "def _helper():\n    pass\n",
                "trackref3d/b.py": "from trackref3d.a import _helper\n",
            },
            "private name _helper",
        ),
    ],
    ids=["module cycle", "package cycle", "benchmark import", "private name"],
)
def test_each_rule_fails_on_a_tree_that_breaks_it(tmp_path, files, words):
    found = problems(_tree(tmp_path, files), packages=("trackref3d",))
    assert any(words in p for p in found), found


def test_a_clean_tree_passes(tmp_path):
    files = {
        "trackref3d/__init__.py": "",
        "trackref3d/synth/__init__.py": "from trackref3d.rle import encode\n",
        "trackref3d/rle.py": "def encode():\n    pass\n",
        "trackref3d/eval/__init__.py": "from trackref3d import synth\n",
    }
    assert problems(_tree(tmp_path, files), packages=("trackref3d",)) == []


def _layered(tmp_path: Path, extra: dict[str, str]) -> Path:
    base = {
        "trackref3d/__init__.py": "from trackref3d.errors import ConfigError\n",
        "trackref3d/errors.py": "class ConfigError(Exception):\n    pass\n",
        "trackref3d/dataset/__init__.py": "",
        "trackref3d/field/__init__.py": "",
        "trackref3d/field/train.py": "from trackref3d.dataset import x\n",
    }
    return _tree(tmp_path, {**base, **extra})


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (
            {"trackref3d/dataset/x.py": "def f():\n    import trackref3d.field\n"},
            "trackref3d/dataset/x.py:2: 'dataset' imports 'field' (trackref3d.field), on a later row than 'dataset'",
        ),
        (
            {"trackref3d/dataset/x.py": "from trackref3d.eval import score\n", "trackref3d/eval/score.py": ""},
            "trackref3d/dataset/x.py:1: 'dataset' imports 'eval' (trackref3d.eval.score), on the same row as 'dataset'",
        ),
        (
            {"trackref3d/dataset/x.py": "", "trackref3d/errors.py": "from trackref3d import dataset\n"},
            "trackref3d/errors.py:1: 'errors' imports 'dataset' (trackref3d.dataset)",
        ),
        (
            {"trackref3d/dataset/x.py": "", "trackref3d/extras/y.py": ""},
            "trackref3d/extras/y.py: package 'extras' has no row in LAYERS",
        ),
    ],
    ids=["later row", "same row", "into the bottom row", "package without a row"],
)
def test_the_layer_order_fails_on_a_tree_that_breaks_it(tmp_path, extra, words):
    found = order_problems(_layered(tmp_path, extra), packages=("trackref3d",))
    assert any(words in p for p in found), found
    order = "; ".join(", ".join(names) for names in LAYERS)
    assert all(f"(the layer order: {order})" in p for p in found), found


def test_a_tree_in_layer_order_passes(tmp_path):
    extra = {
        "trackref3d/dataset/x.py": "from trackref3d.errors import ConfigError\nfrom trackref3d.dataset import y\n",
        "trackref3d/dataset/y.py": "import trackref3d\n",
    }
    assert order_problems(_layered(tmp_path, extra), packages=("trackref3d",)) == []
