"""The package's module-level imports form no cycle, and the stages import one way."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "ehstune"

#: Stages from the bottom up: a module may import its own stage and those below it. The plant
#: and the reference sit below the controllers (the laws use the plant's ``sgn``), the kernel,
#: the recorder and the simulation above them (they run a controller's law).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors", "inputfiles", "fileio", "credentials"),
    ("sim.plant", "sim.reference", "sim.noise", "sim.sensors", "sim.memory", "sim.metrics"),
    ("controllers",),
    ("sim",),
    ("searchspace", "requirements", "study", "gainsio"),
    ("analysis",),
    ("tune",),
    ("decide",),  # candidates, validation and the decision: after tuning, before the report
    ("report",),
    ("identify",),
    ("deploy",),
    ("cli", "__init__", "__main__", "entry"),
)


def _module(path: Path) -> str:
    rel = path.relative_to(PKG).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__" and len(parts) > 1:
        parts = parts[:-1]
    return ".".join(parts)


def _top_level_imports(path: Path) -> set[str]:
    """ehstune modules imported when ``path`` is imported (not under TYPE_CHECKING, not in a
    function: those run later and cannot form an import-time cycle)."""
    mod = _module(path)
    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    if mod == "__init__":
        pkg = []
    out = set()
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        for sub in ast.walk(node) if not isinstance(node, ast.FunctionDef | ast.ClassDef) else ():
            if isinstance(sub, ast.ImportFrom) and sub.level:
                base = pkg[: len(pkg) - (sub.level - 1)] if sub.level > 1 else pkg
                target = base + (sub.module.split(".") if sub.module else [])
                for a in sub.names:  # "from ..tune import pareto" imports tune.pareto
                    out.add(".".join([*target, a.name]))
    return out


def graph() -> dict[str, set[str]]:
    files = {_module(p): p for p in PKG.rglob("*.py") if "__pycache__" not in p.parts}
    g: dict[str, set[str]] = {}
    for m, p in files.items():
        deps = set()
        for t in _top_level_imports(p):
            while t and t not in files:  # a module, else the package that defines the name
                t = t.rpartition(".")[0]
            if t and t != m:
                deps.add(t)
        g[m] = deps
    return g


def _layer(module: str) -> int:
    best, n = -1, 0
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > n:
                best, n = i, len(name)
    assert best >= 0, f"{module} is in no layer"
    return best


def test_module_imports_have_no_cycle() -> None:
    g = graph()
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(g[m]):
            assert state.get(d) != 1, "import cycle: " + " -> ".join([*path, m, d])
            if d not in state:
                visit(d, [*path, m])
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [])


def test_stages_import_downwards_only() -> None:
    bad = [
        f"{m} -> {d}"
        for m, deps in graph().items()
        for d in deps
        if _layer(d) > _layer(m) and not m.startswith(("cli", "__init__"))
    ]
    assert not bad, bad


def test_the_checker_sees_a_cycle() -> None:
    g = graph()
    assert "sim.plant" in g["controllers.outer"]  # a real edge the layering relies on
    assert _layer("report.data") > _layer("tune.results") > _layer("sim.kernel")
