"""Every third-party module the package imports is a declared run-time dependency.

A plain ``pip install .`` (the README's quick start) has only pyproject's dependencies; the
test extra (jsonschema, hypothesis, ...) is installed here, so a stray import of one of them
would pass every other test and still break `hsa demo` on a fresh machine (it once did:
the sweep writer imported jsonschema).
"""

from __future__ import annotations

import ast
import sys
import tomllib

from .conftest import REPO

# import name -> distribution name, where they differ
DIST_OF = {"serial": "pyserial", "foxglove": "foxglove-sdk", "mcap_ros2": "mcap-ros2-support"}


def _requirement_names(reqs: list[str]) -> set[str]:
    names = set()
    for r in reqs:
        for sep in "<>=!~[; ":
            r = r.split(sep)[0]
        names.add(r.strip().lower())
    return names


def _imports(tree: ast.AST):
    """(line, top-level module, inside a function) of every absolute import in ``tree``."""

    def walk(node: ast.AST, in_function: bool):
        for child in ast.iter_child_nodes(node):
            lazy = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                for a in child.names:
                    yield child.lineno, a.name.split(".")[0], in_function
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                yield child.lineno, child.module.split(".")[0], in_function
            yield from walk(child, lazy)

    yield from walk(tree, False)


def test_package_imports_only_declared_dependencies():
    """Run-time dependencies anywhere; an optional extra's package (plot, ros2, live: not the
    test extra) only inside a function, so that importing the module never needs it and the
    command can say which extra to install."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    declared = _requirement_names(project["dependencies"])
    extras = project["optional-dependencies"]
    optional = _requirement_names(
        [r for name, reqs in extras.items() if name != "test" for r in reqs]
    )
    wrong = []
    for path in sorted((REPO / "hsa_cli").rglob("*.py")):
        rel = path.relative_to(REPO).as_posix()
        for line, top, lazy in _imports(ast.parse(path.read_text(encoding="utf-8"))):
            if top in sys.stdlib_module_names or top == "hsa_cli":
                continue
            dist = DIST_OF.get(top, top).lower()
            if dist in declared:
                continue
            if dist in optional:
                if not lazy:
                    wrong.append(f"{rel}:{line} imports the optional {top} at module level")
                continue
            wrong.append(f"{rel}:{line} imports {top}")
    assert not wrong, "not a run-time dependency in pyproject.toml: " + "; ".join(wrong)


def test_an_extra_imported_at_module_level_is_caught(tmp_path):
    code = "import matplotlib\n\ndef f():\n    import foxglove\n    from mcap_ros2 import x\n"
    found = list(_imports(ast.parse(code)))
    assert found == [(1, "matplotlib", False), (4, "foxglove", True), (5, "mcap_ros2", True)]
