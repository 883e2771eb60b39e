"""The package's layout keeps its layering: every import points down (numerics < model <
campaign < calibration < planning, studies, reports < cli), and no module outgrows a room.

The check parses the imports (ast), so it sees imports inside functions too, and it is
tested on a copy of the package with an upward and a sideways import planted in it.
"""

import ast
import shutil
from pathlib import Path

import pytest

import stewart_jax

PACKAGE = Path(stewart_jax.__file__).resolve().parent
# the layers, bottom-up; a layer imports only from layers below it (planning, studies and
# reports are siblings: neither imports another); the root's private modules are leaves
# every layer may use, and the root package itself (the public namespace) is above all
RANK = {"_version": 0, "_config": 0, "numerics": 1, "model": 2, "campaign": 3,
        "calibration": 4, "planning": 5, "studies": 5, "reports": 5, "cli": 6,
        "__main__": 7, "": 8}  # fmt: skip
MAX_LINES = 600


def _module(path: Path, root: Path) -> tuple[str, bool]:
    parts = path.relative_to(root).with_suffix("").parts
    is_init = parts[-1] == "__init__"
    return ".".join(parts[:-1] if is_init else parts), is_init


def _imports(path: Path, module: str, is_init: bool):
    """(line, absolute target inside the package, without 'stewart_jax.') of every import."""
    package = module.split(".") if is_init else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            elif node.module and (node.module + ".").startswith("stewart_jax."):
                target = node.module.removeprefix("stewart_jax").removeprefix(".")
            else:
                continue
            names = [a.name for a in node.names]
            # `from . import x` / `from .. import x` names modules (or root attributes)
            targets = [f"{target}.{n}".strip(".") for n in names] if not node.module else [target]
            for t in targets:
                yield node.lineno, t
        elif isinstance(node, ast.Import):
            for a in node.names:
                if (a.name + ".").startswith("stewart_jax."):
                    yield node.lineno, a.name.removeprefix("stewart_jax").removeprefix(".")


def _layer(module: str) -> str:
    head = module.split(".")[0] if module else ""
    return head if head in RANK else ""  # a root attribute (`from .. import x`): the root


def layering_violations(root: Path) -> list[str]:
    """Every import of a package tree at `root` that points up or sideways, as
    'file:line: source layer imports target'."""
    found = []
    for path in sorted(root.rglob("*.py")):
        module, is_init = _module(path, root)
        source = _layer(module)
        if source == "":  # the root __init__ re-exports everything
            continue
        for line, target in _imports(path, module, is_init):
            layer = _layer(target)
            if layer == source:
                continue
            if RANK[layer] >= RANK[source]:
                found.append(f"{path.relative_to(root)}:{line}: {module} imports "
                             f"stewart_jax.{target or '(the root)'}")  # fmt: skip
    return found


def test_every_import_points_down():
    assert layering_violations(PACKAGE) == []


def test_the_layers_are_the_folders():
    """Each layer is a subpackage; the root holds only the public namespace, its two private
    leaves and `python -m stewart_jax`."""
    folders = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}
    assert folders == {k for k in RANK if k and not k.startswith("_")}
    assert {p.name for p in PACKAGE.glob("*.py")} == {
        "__init__.py", "__main__.py", "_config.py", "_version.py"}  # fmt: skip


@pytest.mark.parametrize(
    ("where", "planted", "expected"),
    [
        ("numerics/lm.py", "from ..cli import main", "numerics.lm imports stewart_jax.cli"),
        ("model/geometry.py", "def f():\n    from stewart_jax.calibration import calibrate",
         "model.geometry imports stewart_jax.calibration"),
        ("planning/sampling.py", "from ..studies import figures",
         "planning.sampling imports stewart_jax.studies"),
        ("reports/content.py", "from .. import __version__",
         "reports.content imports stewart_jax.__version__"),
    ],
    ids=["upward", "inside a function", "sideways", "from the root"],
)
def test_a_planted_upward_import_is_found(tmp_path, where, planted, expected):
    copy = tmp_path / "stewart_jax"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__", "data"))
    target = copy / where
    target.write_text(target.read_text() + "\n\n" + planted + "\n")
    found = layering_violations(copy)
    assert len(found) == 1 and found[0].startswith(where + ":") and found[0].endswith(expected)


def test_no_module_over_600_lines():
    sizes = {str(p.relative_to(PACKAGE)): len(p.read_text().splitlines())
             for p in PACKAGE.rglob("*.py")}  # fmt: skip
    assert {p: n for p, n in sizes.items() if n > MAX_LINES} == {}
    assert max(sizes.values()) > MAX_LINES / 2  # the count is of lines (not of files)


BENCHMARKS = PACKAGE.parent / "benchmarks"


def benchmark_import_cycles(root: Path) -> list[list[str]]:
    """Every cycle of `benchmarks.*` modules importing one another (at the top or inside a
    function), each as the list of modules around it."""
    graph = {}
    for path in sorted(root.glob("*.py")):
        graph[path.stem] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.module else
                     [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            graph[path.stem] |= {n.split(".")[1] for n in names
                                 if n.startswith("benchmarks.") and n.count(".") == 1}
    cycles, done = [], set()

    def walk(node, stack):
        for nxt in sorted(graph.get(node, ())):
            if nxt in stack:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in done:
                walk(nxt, stack + [nxt])
        done.add(node)

    for start in sorted(graph):
        if start not in done:
            walk(start, [start])
    return cycles


def test_benchmarks_are_modules_of_at_most_600_lines_with_no_import_cycle(tmp_path):
    """`python -m benchmarks` is one runner over row-group modules: none imports another
    that imports it back, none is over 600 lines; a planted cycle is found."""
    sizes = {p.name: len(p.read_text().splitlines()) for p in BENCHMARKS.glob("*.py")}
    assert {p: n for p, n in sizes.items() if n > MAX_LINES} == {}
    assert benchmark_import_cycles(BENCHMARKS) == []
    copy = tmp_path / "benchmarks"
    shutil.copytree(BENCHMARKS, copy, ignore=shutil.ignore_patterns("__pycache__", "*.json"))
    timing = copy / "timing.py"
    timing.write_text(timing.read_text() + "\n\ndef f():\n    from benchmarks.run import main\n")
    cycles = benchmark_import_cycles(copy)
    assert cycles and all(c[0] == c[-1] and {"run", "timing"} <= set(c) for c in cycles)
