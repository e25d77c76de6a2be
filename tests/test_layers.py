"""The dependency rules of the layout hold in every import, module level and inside functions.

- codec imports nothing of the project;
- nodes.transport knows no physics: only codec, nodes.errors and itself;
- the plant never imports the estimator or the evaluator;
- the estimator never imports the plant or the evaluator;
- nodes.metrics and nodes.dataset are leaves (numpy only);
- nothing under codec/ or nodes/ imports training (``soc-hil train`` is dispatched by name).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("codec", "nodes", "training")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, mod: str | None = None) -> set[str]:
    """Every project module that ``path`` (module ``mod``) imports, at any depth of the file."""
    mod = mod or _module_name(path)
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            out.add(name)
            out.update(f"{name}.{a.name}" for a in node.names)  # `from nodes import paths`
    return {m for m in out if m.split(".")[0] in PACKAGES}


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    return {_module_name(p): _imports(p) for p in files}


def _under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


RULES = [
    # (importer prefix, allowed prefixes or None, forbidden prefixes)
    ("codec", ("codec",), ()),
    ("nodes.transport", ("codec", "nodes.transport", "nodes.errors", "nodes"), ()),
    ("nodes.plant", None, ("nodes.estimator", "nodes.evaluator", "training")),
    ("nodes.estimator", None, ("nodes.plant", "nodes.evaluator", "training")),
    ("nodes.metrics", ("nodes",), ()),
    ("nodes.dataset", ("nodes",), ()),
    ("nodes", None, ("training",)),
]


def _violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for importer, imported in sorted(graph.items()):
        for prefix, allowed, forbidden in RULES:
            if not _under(importer, prefix):
                continue
            for target in sorted(imported):
                # `from nodes import paths` names the package `nodes` and the module nodes.paths
                if target == "nodes":
                    continue
                if any(_under(target, f) for f in forbidden):
                    bad.append(f"{importer} imports {target} (rule: {prefix} never imports it)")
                if allowed is not None and not any(
                    target == a or (a != "nodes" and _under(target, a)) for a in allowed
                ):
                    bad.append(
                        f"{importer} imports {target} (rule: {prefix} imports only "
                        f"{', '.join(allowed)})"
                    )
    return bad


def test_import_graph_follows_the_layer_rules():
    graph = _graph()
    assert len(graph) > 40  # the walk found the project
    assert _violations(graph) == []


def test_transport_imports_nothing_but_codec_errors_and_itself():
    graph = _graph()
    for mod, imported in graph.items():
        if _under(mod, "nodes.transport"):
            others = {
                t
                for t in imported
                if t != "nodes"
                and not _under(t, "nodes.transport")
                and not _under(t, "codec")
                and not _under(t, "nodes.errors")
            }
            assert others == set(), f"{mod} imports {others}"


def test_leaves_import_no_project_module():
    graph = _graph()
    for leaf in ("nodes.metrics", "nodes.dataset", "nodes.errors", "nodes.paths"):
        assert graph[leaf] == set(), f"{leaf} imports {graph[leaf]}"


@pytest.mark.parametrize(
    ("graph", "expected"),
    [
        ({"nodes.estimator.ekf": {"nodes.plant.pack"}}, "nodes.estimator never imports"),
        ({"nodes.plant.peer": {"nodes.evaluator.metrics"}}, "nodes.plant never imports"),
        ({"nodes.transport.udp": {"nodes.plant.pack"}}, "nodes.transport imports only"),
        ({"codec.messages": {"nodes.errors"}}, "codec imports only"),
        ({"nodes.evaluator.peer": {"training.train"}}, "nodes never imports"),
    ],
)
def test_the_checker_catches_each_kind_of_violation(graph, expected):
    assert any(expected in v for v in _violations(graph))


def test_function_level_and_relative_imports_are_seen(tmp_path):
    src = tmp_path / "x.py"
    src.write_text(
        "def f():\n    from nodes.plant import pack\n    import training.train\n"
        "from .sensor import x\n"
    )
    assert _imports(src, "nodes.plant.live") == {
        "nodes.plant",
        "nodes.plant.pack",
        "training.train",
        "nodes.plant.sensor",
        "nodes.plant.sensor.x",
    }
