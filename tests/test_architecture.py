"""The package's shape (docs/architecture.md): stages import only downward, no cycles, no hidden imports.

Parsed with ast, not imported: the test sees every import statement, also those that would
only run on some path.  A stage may import the stages listed before it in STAGES (and
itself), never one after it; nothing imports the top-level package's own namespace for a
stage it could name directly; function-local imports are allowed only for the optional
dependencies (matplotlib, scipy).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "mpam_codegen"

#: the floors, bottom first; ``version`` is the ground every floor may stand on
STAGES = ("version", "spec", "physics", "calibrate", "targets", "tiers", "emit", "check", "pipeline", "reports", "cli",
          "__main__")
OPTIONAL = ("matplotlib", "scipy")


def _modules() -> dict[str, Path]:
    mods = {}
    for f in PKG.rglob("*.py"):
        parts = ("mpam_codegen",) + f.relative_to(PKG).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = f
    return mods


MODS = _modules()


def _stage(mod: str) -> int | None:
    parts = mod.split(".")
    if len(parts) == 1:
        return len(STAGES)  # the package root re-exports the public API: above everything
    return STAGES.index(parts[1]) if parts[1] in STAGES else None


def _targets(mod: str, node) -> list[str]:
    """The package modules an import statement loads (the submodule rather than its package)."""
    is_pkg = MODS[mod].name == "__init__.py"
    pkg = mod if is_pkg else mod.rsplit(".", 1)[0]
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "mpam_codegen"]
    if node.level:
        base = pkg.split(".")
        base = base[: len(base) - node.level + 1]
        src = ".".join(base + ([node.module] if node.module else []))
    else:
        src = node.module or ""
    if src.split(".")[0] != "mpam_codegen":
        return []
    out = [f"{src}.{a.name}" for a in node.names if f"{src}.{a.name}" in MODS]
    if len(out) < len(node.names):
        out.append(src)
    return out


def _graph():
    edges, local = {}, []
    for mod, f in MODS.items():
        tree = ast.parse(f.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                edges.setdefault(mod, set()).update(t for t in _targets(mod, node) if t != mod)
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                for node in ast.walk(fn):
                    if isinstance(node, (ast.Import, ast.ImportFrom)):
                        top = (node.module or "") if isinstance(node, ast.ImportFrom) else node.names[0].name
                        if getattr(node, "level", 0) or top.split(".")[0] not in OPTIONAL:
                            local.append(f"{f.relative_to(PKG.parent)}:{node.lineno}")
    return edges, local


EDGES, LOCAL = _graph()


def test_the_parser_sees_the_package():
    """The graph is not empty: a broken parser must not make the other tests pass vacuously."""
    assert "mpam_codegen.pipeline.actuator" in MODS
    assert "mpam_codegen.spec" in EDGES["mpam_codegen.pipeline.actuator"] or any(
        t.startswith("mpam_codegen.spec") for t in EDGES["mpam_codegen.pipeline.actuator"])
    assert sum(len(v) for v in EDGES.values()) > 50


def test_no_import_cycles():
    seen, stack, cycles = set(), [], []

    def visit(n):
        if n in stack:
            cycles.append(stack[stack.index(n):] + [n])
            return
        if n in seen:
            return
        seen.add(n)
        stack.append(n)
        for m in sorted(EDGES.get(n, ())):
            visit(m)
        stack.pop()

    for n in sorted(MODS):
        visit(n)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles[:5])


def test_every_module_is_in_a_stage():
    loose = [m for m in MODS if _stage(m) is None]
    assert not loose, f"modules outside the stages {STAGES}: {loose}"


def test_stages_import_only_downward():
    bad = []
    for mod, targets in EDGES.items():
        for t in targets:
            if t not in MODS:
                bad.append(f"{mod} imports {t}, which does not exist")
            elif _stage(t) > _stage(mod):
                bad.append(f"{mod} ({STAGES[_stage(mod)] if _stage(mod) < len(STAGES) else 'package'}) imports "
                           f"{t} ({STAGES[_stage(t)] if _stage(t) < len(STAGES) else 'package'})")
    assert not bad, "\n".join(bad)


def test_nothing_below_reports_imports_a_report():
    bad = [f"{m} -> {t}" for m, ts in EDGES.items() for t in ts
           if ".reports" in t and _stage(m) < STAGES.index("reports")]
    assert not bad, bad


def test_no_function_local_imports():
    assert not LOCAL, "imports inside functions (only matplotlib/scipy may be): " + ", ".join(LOCAL)


@pytest.mark.parametrize("stage", STAGES[1:-2])
def test_each_stage_is_a_package(stage):
    assert (PKG / stage / "__init__.py").is_file()
