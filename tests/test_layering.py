"""The architecture, checked from the source (ARCHITECTURE.md).

Layers import one way: calib ← fusion ← planning. Inside each layer, one
room per kind of code: the library at the package root (and idea folders),
``cli/`` (commands), ``bench/`` (benchmarks), ``sim/`` (simulators; fusion's
is ``phantoms/``). A library module imports no cli, bench or sim module of
any layer; a sim module may import the library and other simulators but no
cli or bench; cli and bench may import anything in their layer or below.
Every import counts, at module level or inside a function, and
``importlib.import_module`` / ``__import__`` with a constant name counts as
an import; one with a computed name hides the dependency and is refused.
There are no import loops between modules, and no module exceeds 500 lines
unless its first lines say why.
"""

from __future__ import annotations

import ast
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("calib", "fusion", "planning")
RANK = {name: i for i, name in enumerate(LAYERS)}
ROOMS = {"cli": "cli", "bench": "bench", "sim": "sim", "phantoms": "sim"}
MAX_LINES = 500
LONG_REASON = "# long module:"


@dataclass(frozen=True)
class Import:
    source: str      # importing module, dotted
    target: str      # imported module, dotted (resolved to a module file of the tree)
    line: int


def module_files(root: Path) -> dict[str, Path]:
    """Dotted module name → file, for every module of the three layers under ``root``."""
    out = {}
    for layer in LAYERS:
        for path in sorted((root / layer).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def room_of(module: str) -> str:
    """``library``, ``cli``, ``bench`` or ``sim``: the room a module sits in."""
    parts = module.split(".")
    return ROOMS.get(parts[1], "library") if len(parts) > 1 else "library"


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is a module of the tree (None: a third-party one)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        candidate = ".".join(parts[:k])
        if candidate in modules:
            return candidate
    return None


def _package_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


class _Visitor(ast.NodeVisitor):
    def __init__(self, module: str, path: Path, modules: dict[str, Path]):
        self.module, self.path, self.modules = module, path, modules
        self.imports: list[Import] = []
        self.hidden: list[str] = []

    def _add(self, name: str, line: int) -> None:
        target = _resolve(name, self.modules)
        if target is not None and target != self.module:
            self.imports.append(Import(self.module, target, line))

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node.lineno)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        base = node.module or ""
        if node.level:
            package = _package_of(self.module, self.path).split(".")
            up = package[: len(package) - (node.level - 1)]
            base = ".".join(up + ([base] if base else []))
        for alias in node.names:
            # `from fusion import mrf` imports the module fusion.mrf when there is one
            full = f"{base}.{alias.name}"
            self._add(full if full in self.modules else base, node.lineno)

    def visit_Call(self, node: ast.Call) -> None:
        func = node.func
        name = (func.attr if isinstance(func, ast.Attribute) else
                func.id if isinstance(func, ast.Name) else None)
        if name in ("import_module", "__import__") and node.args:
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                self._add(arg.value, node.lineno)
            else:
                self.hidden.append(f"{self.module}:{node.lineno}")
        self.generic_visit(node)


def collect(root: Path) -> tuple[list[Import], list[str]]:
    """Every import between the tree's modules, and the imports whose name is computed."""
    modules = module_files(root)
    imports, hidden = [], []
    for module, path in modules.items():
        visitor = _Visitor(module, path, modules)
        visitor.visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
        imports += dict.fromkeys(visitor.imports)   # one per (source, target, line)
        hidden += visitor.hidden
    return imports, hidden


def violations(imports: list[Import]) -> list[str]:
    """Each import that breaks the layer or the room rules, as ``source:line -> target (why)``."""
    out = []
    for imp in imports:
        src_layer, dst_layer = imp.source.split(".")[0], imp.target.split(".")[0]
        src_room, dst_room = room_of(imp.source), room_of(imp.target)
        why = None
        if RANK[dst_layer] > RANK[src_layer]:
            why = f"{src_layer} imports the higher layer {dst_layer}"
        elif src_room == "library" and dst_room != "library":
            why = f"library code imports a {dst_room} module"
        elif src_room == "sim" and dst_room in ("cli", "bench"):
            why = f"a simulator imports a {dst_room} module"
        if why:
            out.append(f"{imp.source}:{imp.line} -> {imp.target} ({why})")
    return out


def cycles(imports: list[Import]) -> list[list[str]]:
    """The import loops: strongly connected components of more than one module (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for imp in imports:
        graph.setdefault(imp.source, set()).add(imp.target)
        graph.setdefault(imp.target, set())
    index, low, on_stack, stack, found = {}, {}, set(), [], []
    counter = [0]

    def connect(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return found


def long_modules(root: Path) -> list[str]:
    """Modules over MAX_LINES lines whose first lines do not give a reason."""
    out = []
    for module, path in module_files(root).items():
        lines = path.read_text(encoding="utf-8").splitlines()
        if len(lines) > MAX_LINES and not any(LONG_REASON in ln for ln in lines[:3]):
            out.append(f"{module}: {len(lines)} lines")
    return out


# ------------------------------------------------------------------ the real tree


def test_every_layer_and_room_has_modules():
    rooms = {(m.split(".")[0], room_of(m)) for m in module_files(ROOT)}
    for layer in LAYERS:
        for room in ("library", "cli", "bench", "sim"):
            assert (layer, room) in rooms, f"{layer} has no {room} module"


def test_imports_follow_the_layers_and_rooms():
    imports, _ = collect(ROOT)
    assert imports, "no imports found: the checker is blind"
    assert not violations(imports), "\n".join(violations(imports))


def test_no_hidden_imports():
    _, hidden = collect(ROOT)
    assert not hidden, f"importlib with a computed module name: {hidden}"


def test_no_import_loops():
    imports, _ = collect(ROOT)
    assert not cycles(imports), f"import loops: {cycles(imports)}"


def test_no_module_is_too_long():
    assert not long_modules(ROOT), long_modules(ROOT)


# ------------------------------------------------------------------ the checker on a fixture


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for layer in LAYERS:
        (tmp_path / layer).mkdir(exist_ok=True)
        (tmp_path / layer / "__init__.py").touch()
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        for parent in path.relative_to(tmp_path).parents:
            if str(parent) != "." and not (tmp_path / parent / "__init__.py").exists():
                (tmp_path / parent / "__init__.py").touch()
        path.write_text(textwrap.dedent(text))
    return tmp_path


# Each of the defects the architecture issue found, in miniature.
DEFECTS = {
    "library imports a command module (and back: a loop)": {
        "fusion/reconstruction/batch.py": """
            def run():
                from fusion.cli.reconstruct import load_image_to_probe
            """,
        "fusion/cli/reconstruct.py": "from fusion.reconstruction import batch\n",
    },
    "library imports a cli module": {
        "planning/puncture.py": "def f():\n    from fusion.cli.slices import succeeded\n",
        "fusion/cli/slices.py": "succeeded = None\n",
    },
    "library imports a bench module": {
        "calib/probe_recording.py": "from calib.bench.report import jsonable\n",
        "calib/bench/report.py": "jsonable = None\n",
    },
    "library imports a simulator": {
        "planning/breathing.py": "from fusion.phantoms.abdomen import breathing_displacement\n",
        "fusion/phantoms/abdomen.py": "breathing_displacement = None\n",
    },
    "a simulator imports a benchmark": {
        "calib/sim/ultrasound.py": "import calib.bench.probe\n",
        "calib/bench/probe.py": "",
    },
    "a lower layer imports a higher one": {
        "fusion/cpd.py": "from planning import plan\n",
        "planning/plan.py": "",
    },
}


@pytest.mark.parametrize("defect", sorted(DEFECTS))
def test_checker_finds_each_defect(tmp_path, defect):
    root = _tree(tmp_path, DEFECTS[defect])
    imports, _ = collect(root)
    assert violations(imports), f"not seen: {defect}"
    if "loop" in defect:
        assert cycles(imports), f"loop not seen: {defect}"


def test_checker_sees_importlib_string_lists(tmp_path):
    root = _tree(tmp_path, {
        "calib/cli/__init__.py": """
            import importlib
            MODULES = ["calib.cli.tools"]
            def add():
                for name in MODULES:
                    importlib.import_module(name)
            """,
        "calib/cli/tools.py": "",
        "calib/phantom.py": "import importlib\nimportlib.import_module('calib.sim.fake')\n",
        "calib/sim/fake.py": "",
    })
    imports, hidden = collect(root)
    assert hidden == ["calib.cli:6"]
    assert any("calib.phantom:2 -> calib.sim.fake" in v for v in violations(imports))


def test_checker_finds_loops_through_function_imports(tmp_path):
    root = _tree(tmp_path, {
        "calib/phantom.py": "def load():\n    from calib.io.plus_config import read\n",
        "calib/io/plus_config.py": "from calib.phantom import Wire\n",
        "calib/io/errors.py": "",
    })
    imports, _ = collect(root)
    assert cycles(imports) == [["calib.io.plus_config", "calib.phantom"]]


def test_checker_allows_what_the_rooms_allow(tmp_path):
    root = _tree(tmp_path, {
        "calib/transforms.py": "import numpy\n",
        "calib/sim/tracking.py": "from calib import transforms\n",
        "fusion/phantoms/abdomen.py": "from calib.sim import tracking\nfrom fusion import mrf\n",
        "fusion/mrf.py": "from calib.transforms import apply\n",
        "fusion/bench/slices.py": "from fusion.phantoms import abdomen\nfrom fusion.cli import x\n",
        "fusion/cli/x.py": "from fusion.bench import slices\n",
        "planning/cli/__init__.py": "from fusion.cli import x\nfrom planning.sim import twin\n",
        "planning/sim/twin.py": "from fusion.phantoms.abdomen import make\n",
    })
    imports, hidden = collect(root)
    assert not violations(imports) and not hidden
    targets = {(i.source, i.target) for i in imports}
    assert ("fusion.phantoms.abdomen", "fusion.mrf") in targets   # `from fusion import mrf`
    assert ("planning.sim.twin", "fusion.phantoms.abdomen") in targets


def test_long_module_needs_a_reason(tmp_path):
    body = "x = 1\n" * (MAX_LINES + 1)
    root = _tree(tmp_path, {"calib/big.py": body,
                            "calib/big_ok.py": f"{LONG_REASON} one table of constants\n" + body})
    assert long_modules(root) == [f"calib.big: {MAX_LINES + 1} lines"]
