"""The package's shape: one sub-package per stage, each importing only the stages below it.

The graph is read from the source (every ``import`` and ``from … import`` of ``stt_sym``, at
module level or inside a function), so a function-local import cannot hide a circle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "stt_sym"

#: The stages from the bottom up; a module may import its own stage and the stages before it.
LAYERS = (
    ("errors", "data", "ode", "memo"),
    ("task",),
    ("plan",),
    ("tubes",),
    ("control",),
    ("verify",),
    ("sim", "synthesis"),
    ("export",),
    ("study",),
    ("bench", "cli"),
    ("__init__",),
)
RANK = {name: i for i, names in enumerate(LAYERS) for name in names}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _imports(path: Path, known: set[str]) -> set[str]:
    """The stt_sym modules a file imports (``from pkg import module`` resolved to the module)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "stt_sym"}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "stt_sym":
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.add(sub if sub in known else node.module)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {m: _imports(p, known) - {m} for m, p in mods.items()}


def _stage(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_every_module_belongs_to_a_stage():
    assert {_stage(m) for m in _graph()} <= set(RANK), "a new top-level module needs a place in LAYERS"


def test_no_import_circle():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if d not in graph:
                continue
            if state.get(d) == 1:
                cycle = [*stack[stack.index(d) :], d]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_a_stage_imports_only_the_stages_below_it():
    bad = []
    for m, deps in sorted(_graph().items()):
        if m == "stt_sym":  # the package's public face re-exports every stage
            continue
        for d in sorted(deps):
            if d == "stt_sym":
                if RANK[_stage(m)] < RANK["bench"]:  # benchmarks and the CLI are users of the public API
                    bad.append(f"{m} imports the package root")
            elif RANK[_stage(d)] > RANK[_stage(m)]:
                bad.append(f"{m} ({_stage(m)}) imports {d} ({_stage(d)})")
            elif RANK[_stage(d)] == RANK[_stage(m)] and _stage(d) != _stage(m):
                bad.append(f"{m} ({_stage(m)}) imports its peer stage {d}")
    assert not bad, "; ".join(bad)


def test_the_core_never_imports_the_baselines_or_the_paper():
    for m, p in _modules().items():
        src = p.read_text(encoding="utf-8")
        tree = ast.parse(src)
        for node in ast.walk(tree):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            assert not any(n.split(".")[0] in ("comparisons", "paper") for n in names), m


def test_the_graph_reader_sees_a_function_local_circle(tmp_path):
    """The checks above are only as good as the reader: it must see imports inside functions."""
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from stt_sym.study.engine import run_method\n")
    assert _imports(f, {"stt_sym.study.engine"}) == {"stt_sym.study.engine"}


#: The study engine's modules by job, each importing only those before it.
STUDY_ORDER = ("stats", "tasks", "rows", "timing", "execution", "journal", "engine")


def test_the_study_engine_modules_import_only_those_before_them():
    graph = _graph()
    rank = {f"stt_sym.study.{m}": k for k, m in enumerate(STUDY_ORDER)}
    bad = [f"{m} imports {d}" for m in rank for d in sorted(graph[m]) if d in rank and rank[d] > rank[m]]
    assert not bad, "; ".join(bad)


def test_the_engine_is_a_facade_of_the_modules_that_define_its_names():
    """``stt_sym.study.engine`` defines nothing: every public name is another study module's object."""
    import importlib

    engine = importlib.import_module("stt_sym.study.engine")
    tree = ast.parse((ROOT / "study" / "engine.py").read_text(encoding="utf-8"))
    assert not [n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
    for name in engine.__all__:
        assert getattr(getattr(engine, name), "__module__", None) != "stt_sym.study.engine", name


def test_the_readme_is_a_front_door():
    """README stays short (at most 250 lines): measured tables go to docs/ and paper/NOTES.md, and
    its verdict section exists."""
    text = (ROOT.parent / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    assert "## Which method when" in text
