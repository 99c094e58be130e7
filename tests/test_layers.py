"""The import layers of the repository (issue 9), read from the source with ``ast``.

Every import of every ``.py`` file under ``SCANNED`` is checked, function bodies included:

  * no import points up ``LAYERS`` (a module may import its own layer and the ones below);
  * launch scripts and benchmarks never import each other (``ENTRY_POINTS``);
  * an import inside a function body needs a comment that says why (an optional heavy
    dependency such as torch, metaworld, mujoco or cv2) on its line or the line before; a
    comment above a block of imports (consecutive but for blank lines) covers the block.

Failures name ``file:line``. A module is placed by the longest prefix in ``LAYERS`` that
matches its dotted name; modules of ``tests/`` are imported by their bare names
(``import tiny_monitor``), so those names count as ``tests`` too. Third-party imports are not
layered (only the function-body rule applies to them).
"""

from __future__ import annotations

import ast
import io
import pathlib
import tokenize

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Bottom to top. A module may import from its own layer and from the layers before it.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("core", ("rmjax",)),  # every rmjax module not named below: sharding, lora, losses, metrics, data, ...
    ("models", ("rmjax.models",)),
    ("train, evaluation", ("rmjax.train", "rmjax.evaluation")),
    ("convert, serve, orchestrator, runs", ("rmjax.convert", "rmjax.serve", "rmjax.orchestrator", "rmjax.runs")),
    ("data pipelines", ("data_pipelines",)),
    ("configs", ("configs",)),
    ("launch, benchmarks", ("launch", "benchmarks")),
    ("tests", ("tests",)),
)
# Entry points: each is run on its own and never imports another one.
ENTRY_POINTS = ("launch", "benchmarks")
SCANNED = ("rmjax", "data_pipelines", "configs", "launch", "benchmarks")


def _layer_of_prefix() -> dict[str, int]:
    table = {}
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            table[prefix] = index
    return table


LAYER_OF_PREFIX = _layer_of_prefix()
TEST_MODULES = frozenset(path.stem for path in (ROOT / "tests").glob("*.py"))


def layer_of(module: str) -> int | None:
    """Index in ``LAYERS`` of a dotted module name, or None for a third-party module."""
    if module.split(".")[0] in TEST_MODULES:
        return LAYER_OF_PREFIX["tests"]
    parts = module.split(".")
    for end in range(len(parts), 0, -1):
        prefix = ".".join(parts[:end])
        if prefix in LAYER_OF_PREFIX:
            return LAYER_OF_PREFIX[prefix]
    return None


def module_name(path: pathlib.Path) -> str:
    """``rmjax/serve/bundle.py`` -> ``rmjax.serve.bundle``; ``__init__.py`` names its package."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(dotted: str) -> bool:
    path = ROOT.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imported_modules(node: ast.Import | ast.ImportFrom, module: str, is_package: bool) -> list[str]:
    """The dotted modules an import statement loads (``from a import b`` -> ``a.b`` if that is a
    module of this repository, else ``a``); relative imports are resolved against ``module``."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:
        package = module.split(".") if is_package else module.split(".")[:-1]
        package = package[: len(package) - (node.level - 1)]
        base = ".".join(package + ([base] if base else []))
    names = [f"{base}.{alias.name}" for alias in node.names if _is_module(f"{base}.{alias.name}")]
    return names or [base]


def _comment_lines(source: str) -> set[int]:
    tokens = tokenize.generate_tokens(io.StringIO(source).readline)
    return {tok.start[0] for tok in tokens if tok.type == tokenize.COMMENT}


def _function_body_imports(tree: ast.AST, lines: list[str]) -> dict[int, int]:
    """``{line: first line of its block}`` of the imports inside any function (methods and nested
    functions too); a block is a run of import statements with nothing but blank lines between."""
    spans = {}
    for func in ast.walk(tree):
        if isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(func):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    spans[node.lineno] = node.end_lineno
    first = {}
    for line in sorted(spans):
        above = line - 1
        while above >= 1 and not lines[above - 1].strip():
            above -= 1
        previous = [start for start, end in spans.items() if end == above]
        first[line] = first[previous[0]] if previous else line
    return first


def _explained(line: int, block_start: int, comments: set[int]) -> bool:
    """A comment on the import's line, on an earlier line of its block, or on the line above the block."""
    return any(block_start - 1 <= number <= line for number in comments)


def violations(path: pathlib.Path, source: str) -> list[str]:
    """Every rule the file at ``path`` (text ``source``) breaks, as ``file:line: message``."""
    module = module_name(path)
    own = layer_of(module)
    assert own is not None, f"{path}: not in LAYERS"
    tree = ast.parse(source, filename=str(path))
    in_function = _function_body_imports(tree, source.splitlines())
    comments = _comment_lines(source) if in_function else set()
    where = path.relative_to(ROOT)
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        for target in imported_modules(node, module, path.name == "__init__.py"):
            layer = layer_of(target)
            if layer is None:
                continue
            if layer > own:
                found.append((node.lineno, f"{module} ({LAYERS[own][0]}) imports {target} "
                                           f"({LAYERS[layer][0]}), a higher layer"))
            elif module.split(".")[0] in ENTRY_POINTS and target.split(".")[0] in ENTRY_POINTS:
                found.append((node.lineno, f"entry point {module} imports entry point {target}"))
        if node.lineno in in_function and not _explained(node.lineno, in_function[node.lineno], comments):
            found.append((node.lineno, "import inside a function without a comment saying why "
                                       "(move it to the top of the module)"))
    return [f"{where}:{line}: {message}" for line, message in sorted(found, key=lambda item: item[0])]


def scanned_files() -> list[pathlib.Path]:
    return sorted(path for top in SCANNED for path in (ROOT / top).rglob("*.py"))


def test_no_import_points_up_the_layers():
    found = [line for path in scanned_files() for line in violations(path, path.read_text())]
    assert not found, f"{len(found)} import(s) break the layers (tests/test_layers.py):\n" + "\n".join(found)


def test_every_scanned_folder_has_python_files():
    counts = {top: len(list((ROOT / top).rglob("*.py"))) for top in SCANNED}
    assert all(counts.values()), counts


@pytest.mark.parametrize("source, expected", [
    ("from configs import common\n", ["imports configs.common (configs), a higher layer"]),
    ("def f():\n    from rmjax.serve import bundle\n",
     ["imports rmjax.serve.bundle (convert, serve, orchestrator, runs), a higher layer",
      "import inside a function without a comment"]),
    ("def f():\n    import torch  # optional heavy dependency\n", []),
    ("def f():\n    # optional heavy dependency\n    import torch\n", []),
    ("def f():\n    # optional heavy dependencies\n    import torch\n"
     "    from transformers import (\n        A,\n    )\n\n    import cv2\n", []),
    ("class C:\n    def method(self):\n        import numpy\n", ["import inside a function without a comment"]),
    ("def f():\n    import torch  # optional\n    x = 1\n    import cv2\n", ["import inside a function"]),
    ("def f():\n    import numpy\n", ["import inside a function without a comment"]),
    ("import tiny_monitor\n", ["imports tiny_monitor (tests), a higher layer"]),
    ("from . import checkpoint\nfrom ..models import monitor\n", []),
    ("from ..serve import steps\n", ["imports rmjax.serve.steps"]),
    ("import jax\nfrom rmjax import sharding\n", []),
])
def test_the_checker_itself(source, expected):
    """The rules on small sources placed as ``rmjax/train/_layers_probe.py`` (core and models below it)."""
    found = violations(ROOT / "rmjax" / "train" / "_layers_probe.py", source)
    assert len(found) == len(expected), found
    for line, fragment in zip(found, expected):
        assert line.startswith("rmjax/train/_layers_probe.py:") and fragment in line, (line, fragment)


def test_entry_points_never_import_each_other():
    found = violations(ROOT / "benchmarks" / "_layers_probe.py", "from launch import pretrain\n")
    assert found == ["benchmarks/_layers_probe.py:1: entry point benchmarks._layers_probe imports entry point "
                     "launch.pretrain"]
