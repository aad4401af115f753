"""The package's layering, read from the code's own imports (docs/architecture.md states the rules in words).

Every `import pedlog...` and `from pedlog... import ...` counts, at module level or inside a function (a lazy import
is still a dependency), and so do imports under `if TYPE_CHECKING:`. The test fails on:
- an import from a room into a room it may not use (a stage reaching sideways or a lower layer climbing up);
- any import of `pedlog.cli` from outside `pedlog/cli/` and `pedlog/__main__.py`;
- a third-party library that one room owns imported from elsewhere (onnxruntime, rerun, filterpy, torch, ray);
- an import cycle between modules.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "pedlog"

# Room of a module: the first component below `pedlog`, with the shared base modules grouped as "base".
BASE = {"errors", "types", "paths", "cmdline", "version", "signals", "lazyimport", "cores"}
STAGES = {"io", "perception", "tracking", "review"}

# Which rooms each room may import (its own is always allowed). Stages import only the base, but for two consumer
# edges that follow the flow: tracking uses perception's geometry and box math (the smoother fuses the two range
# estimates the way geometry defines them; the tracker matches by IoU), and review reads logs through io (`info`, the
# readers of annotated outputs).
ALLOWED: dict[str, set[str]] = {
    "base": set(),
    "io": {"base"},
    "perception": {"base"},
    "tracking": {"base", "perception"},
    "review": {"base", "io"},
    "pipeline": {"base", *STAGES},
    "batch": {"base", "io", "pipeline"},
    "testing": {"base", "io"},
    "sample": {"base", "testing"},
    "tools": {"base", *STAGES, "pipeline", "testing", "sample"},
    "datasets": {"base", "perception"},
    "evaluation": {"base", *STAGES, "testing", "datasets"},
    "training": {"base", *STAGES, "datasets", "evaluation"},
    "models": set(),
    "schemas": set(),
    "cli": {"base", *STAGES, "pipeline", "batch", "tools", "api"},
    "main": {"cli"},
    # The public API re-exports the stages and the pipeline (lazily: `import pedlog` stays light).
    "api": {"base", *STAGES, "pipeline"},
}

# Third-party libraries confined to the modules that own them (module name prefixes).
OWNED_LIBRARIES: dict[str, tuple[str, ...]] = {
    "onnxruntime": ("pedlog.perception.detector", "pedlog.training."),
    "rerun": ("pedlog.review.viz",),
    "filterpy": ("pedlog.tracking.smoothing",),
    "torch": ("pedlog.training.",),
    "ray": ("pedlog.batch.engines",),
    # PyAV: decoding in pedlog.io.video, encoding in the test logs' writer.
    "av": ("pedlog.io.video", "pedlog.testing.videologs"),
    # JPEG decoding (OpenCV stays free to use: images are its trade everywhere).
    "simplejpeg": ("pedlog.io.pixels",),
}


def module_name(path: Path) -> str:
    """Return the dotted module name of a file under pedlog/."""
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    """Return {module name: file} for every module of the package."""
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def room(name: str) -> str:
    """Return the room of a dotted pedlog module name."""
    parts = name.split(".")
    if len(parts) == 1:
        return "api"
    if parts[1] == "__main__":
        return "main"
    return "base" if parts[1] in BASE else parts[1]


def imported_names(path: Path, known: set[str]) -> Iterator[tuple[int, str]]:
    """Yield (line, module) for each import in a file: pedlog modules resolved to the module file imported."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: relative import (ruff's TID252 should have caught it)"
            base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                # `from pedlog.io import decode` imports the module pedlog.io.decode (and pedlog.io's __init__ first).
                yield node.lineno, sub if sub in known else base


def pedlog_edges() -> list[tuple[str, int, str]]:
    """Return (importer, line, imported) for every import of a pedlog module inside the package."""
    mods = modules()
    known = set(mods)
    edges = []
    for name, path in mods.items():
        for line, target in imported_names(path, known):
            if target == "pedlog" or target.startswith("pedlog."):
                resolved = target
                while resolved not in known:  # `from pedlog.x import y` of a name: the module pedlog.x
                    resolved = resolved.rsplit(".", 1)[0]
                edges.append((name, line, resolved))
    return edges


def test_the_package_has_the_rooms_the_rules_name() -> None:
    rooms = {room(m) for m in modules()}
    assert rooms <= set(ALLOWED), f"rooms without rules: {sorted(rooms - set(ALLOWED))}; add them to ALLOWED"
    assert {"io", "perception", "tracking", "review", "pipeline", "cli", "testing", "tools"} <= rooms


def test_imports_follow_the_layers() -> None:
    bad = []
    for importer, line, imported in sorted(set(pedlog_edges())):
        src, dst = room(importer), room(imported)
        if dst == src or dst in ALLOWED[src]:
            continue
        bad.append(f"{importer}:{line} imports {imported} ({src} -> {dst})")
    assert not bad, "imports across the layers:\n" + "\n".join(bad)


def test_nothing_below_the_cli_imports_it() -> None:
    bad = [
        f"{importer}:{line} imports {imported}"
        for importer, line, imported in pedlog_edges()
        if room(imported) == "cli" and room(importer) not in ("cli", "main")
    ]
    assert not bad, "\n".join(bad)


def test_owned_libraries_stay_in_their_modules() -> None:
    mods = modules()
    bad = []
    for name, path in mods.items():
        for line, target in imported_names(path, set(mods)):
            top = target.split(".")[0]
            owners = OWNED_LIBRARIES.get(top)
            if owners and not any(name == o or (o.endswith(".") and name.startswith(o)) for o in owners):
                bad.append(f"{name}:{line} imports {target} (owned by {', '.join(owners)})")
    assert not bad, "\n".join(bad)


def test_no_import_cycles() -> None:
    graph: dict[str, set[str]] = {m: set() for m in modules()}
    for importer, _line, imported in pedlog_edges():
        if imported != importer:
            graph[importer].add(imported)
        # Importing a.b.c runs a/__init__ and a/b/__init__ first: those are dependencies too.
        parts = imported.split(".")
        for k in range(2, len(parts)):
            parent = ".".join(parts[:k])
            if parent in graph and parent != importer and not importer.startswith(parent + "."):
                graph[importer].add(parent)
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join([*c, c[0]]) for c in cycles)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Return the strongly connected components with more than one module (Tarjan), each as a sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


@pytest.mark.parametrize(
    ("graph", "expected"),
    [
        ({"a": {"b"}, "b": {"a"}, "c": set()}, [["a", "b"]]),
        ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
        ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, [["a", "b", "c"]]),
    ],
)
def test_the_cycle_finder_finds_cycles(graph: dict[str, set[str]], expected: list[list[str]]) -> None:
    assert _cycles(graph) == expected


def test_the_layer_rules_catch_a_climbing_import(tmp_path: Path) -> None:
    """The rules themselves: io importing the pipeline, or perception importing io, is refused."""
    assert "pipeline" not in ALLOWED["io"] and "io" not in ALLOWED["perception"]
    assert room("pedlog.io.source") == "io" and room("pedlog.errors") == "base" and room("pedlog") == "api"
    fake = tmp_path / "m.py"
    fake.write_text("def f():\n    from pedlog.pipeline import run\n")
    assert list(imported_names(fake, {"pedlog.pipeline"})) == [(2, "pedlog.pipeline")]
