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
DIST_OF = {"serial": "pyserial"}
# optional extras, imported only behind a one-line "install hsa[...]" error
OPTIONAL = {"matplotlib": "hsa_cli/plots.py"}


def _requirement_names(reqs: list[str]) -> set[str]:
    names = set()
    for r in reqs:
        for sep in "<>=!~[; ":
            r = r.split(sep)[0]
        names.add(r.strip().lower())
    return names


def test_package_imports_only_declared_dependencies():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    declared = _requirement_names(project["dependencies"])
    wrong = []
    for path in sorted((REPO / "hsa_cli").rglob("*.py")):
        rel = path.relative_to(REPO).as_posix()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top in sys.stdlib_module_names or top == "hsa_cli":
                    continue
                if OPTIONAL.get(top) == rel:
                    continue
                if DIST_OF.get(top, top).lower() not in declared:
                    wrong.append(f"{rel}:{node.lineno} imports {top}")
    assert not wrong, "not a run-time dependency in pyproject.toml: " + "; ".join(wrong)
