"""What importing the entry points costs: ``import trackref3d.cli`` and ``import services.app`` load
neither torch nor Ray (each checked in a fresh interpreter), so ``trackref3d --help`` and the
service's start do not pay for them; naming the trackers and backends loads none of them either.

The lazy packages (``trackref3d.tracking``, ``trackref3d.synth``) name each public name twice, once
for mypy under ``TYPE_CHECKING`` and once for :pep:`562`'s ``__getattr__``; the two must agree.

Each check also runs on a small tree made to break it, so none of them can pass vacuously.
"""

from __future__ import annotations

import ast
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "ray")
LAZY_PACKAGES = ("trackref3d.tracking", "trackref3d.synth", "trackref3d.field", "trackref3d.fit")

# Run in the fresh interpreter: a finder first on sys.meta_path that notes, for the first import of
# each heavy package, the chain of the tree's files that led to it (and finds nothing itself).
_PROBE = """
import json, sys, traceback
heavy, root, statement = json.loads(sys.argv[1])
chains = {}
class Probe:
    def find_spec(self, name, path=None, target=None):
        top = name.partition(".")[0]
        if top in heavy and top not in chains:
            frames = [f for f in traceback.extract_stack()[:-1] if f.filename.startswith(root)]
            chains[top] = " -> ".join(f"{f.filename[len(root):].lstrip('/')}:{f.lineno}" for f in frames)
        return None
sys.meta_path.insert(0, Probe())
exec(statement)
loaded = {m.partition(".")[0] for m in sys.modules}
print(json.dumps({h: chains.get(h, "?") for h in heavy if h in loaded}))
"""


def heavy_imports(statement: str, heavy=HEAVY, path: tuple[Path, ...] = (), root: Path = ROOT) -> dict[str, str]:
    """The ``heavy`` top-level packages that ``statement`` loads in a fresh interpreter (with ``path``
    and the tree first on ``sys.path``), each with the chain of files under ``root`` that imported it."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([*map(str, path), str(ROOT), env.get("PYTHONPATH", "")])
    args = json.dumps([list(heavy), str(root), statement])
    done = subprocess.run([sys.executable, "-c", _PROBE, args], capture_output=True, text=True, env=env, cwd=root, timeout=120)
    assert done.returncode == 0, f"{statement!r} failed in a fresh interpreter:\n{done.stderr[-3000:]}"
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "statement",
    [
        "import trackref3d.cli",
        "import services.app",
        # The registries' names (job options, request models) run the plugins, SynthRef's included.
        "from trackref3d.tracking import trackers; assert 'oracle' in trackers()",
        "from trackref3d.perception import registry; assert 'simulated' in registry.known('detector')",
        "import trackref3d.tracking, trackref3d.synth, trackref3d.field",
        # The training settings, which the command line and the service's request models are made of.
        "from trackref3d.field import TrainConfig; TrainConfig(max_steps=0)",
    ],
)
def test_the_entry_points_import_neither_torch_nor_ray(statement):
    found = heavy_imports(statement)
    assert not found, "\n".join(f"{statement!r} imports {h}: {chain}" for h, chain in found.items())


def test_the_check_fails_on_a_module_that_imports_torch(tmp_path):
    # A stand-in torch first on sys.path: the real one is neither needed nor loaded.
    files = {
        "torch/__init__.py": "",
        "heavyapp/__init__.py": "from heavyapp import model\n",
        "heavyapp/model.py": "import torch\n",
        "lightapp/__init__.py": "def run():\n    import torch\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    found = heavy_imports("import heavyapp", path=(tmp_path,), root=tmp_path)
    assert found == {"torch": "heavyapp/__init__.py:1 -> heavyapp/model.py:1"}
    assert heavy_imports("import lightapp", path=(tmp_path,), root=tmp_path) == {}
    assert heavy_imports("import lightapp; lightapp.run()", path=(tmp_path,), root=tmp_path).keys() == {"torch"}


def declared(path: Path) -> dict[str, str]:
    """Name -> module of the ``from MODULE import NAME`` lines under ``if TYPE_CHECKING:`` in ``path``."""
    out = {}
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.If) and ast.unparse(node.test) == "TYPE_CHECKING":
            for imp in node.body:
                if isinstance(imp, ast.ImportFrom) and imp.module:
                    out.update({a.asname or a.name: imp.module for a in imp.names})
    return out


def lazy_problems(package: str) -> list[str]:
    """Where a lazy package's names disagree: ``__all__`` against its ``TYPE_CHECKING`` imports, and
    each name as ``__getattr__`` gives it against the object in the module declared for it."""
    pkg = importlib.import_module(package)
    names = declared(Path(pkg.__file__ or ""))
    out = [f"{package}: {n} is in __all__ but not imported under TYPE_CHECKING" for n in set(pkg.__all__) - set(names)]
    out += [f"{package}: {n} is imported under TYPE_CHECKING but not in __all__" for n in set(names) - set(pkg.__all__)]
    for name, module in sorted(names.items()):
        try:
            got = getattr(pkg, name)
        except AttributeError as exc:
            out.append(f"{package}.{name}: {exc}")
            continue
        if got is not getattr(importlib.import_module(module), name):
            out.append(f"{package}.{name} is not {module}.{name}")
    return sorted(out)


@pytest.mark.parametrize("package", LAZY_PACKAGES)
def test_a_lazy_package_gives_the_names_it_declares(package):
    assert lazy_problems(package) == []


def test_the_lazy_check_fails_on_a_package_that_disagrees(tmp_path, monkeypatch):
    (tmp_path / "lazypkg").mkdir()
    (tmp_path / "lazypkg" / "a.py").write_text("f = 1\ng = 2\n")
    (tmp_path / "lazypkg" / "__init__.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from lazypkg.a import f, g\n"
        "def __getattr__(name):\n"
        "    if name == 'f':\n        return 2\n"
        "    raise AttributeError(name)\n"
        "__all__ = ['f', 'h']\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert lazy_problems("lazypkg") == [
        "lazypkg.f is not lazypkg.a.f",
        "lazypkg.g: g",
        "lazypkg: g is imported under TYPE_CHECKING but not in __all__",
        "lazypkg: h is in __all__ but not imported under TYPE_CHECKING",
    ]
