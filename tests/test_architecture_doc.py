"""docs/architecture.md places every module of the package: a module added without a word
there fails here (issue 16: the map is redrawn to match, and must stay matched)."""

from __future__ import annotations

import re
from pathlib import Path

from hsa_cli.cli.app import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "hsa_cli"
DOC = ROOT / "docs" / "architecture.md"


def test_every_module_is_placed_in_the_architecture_doc():
    words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", DOC.read_text(encoding="utf-8")))
    command_modules = {module for module, _ in COMMANDS.values()}  # "one module per command"
    missing = sorted(
        str(p.relative_to(PACKAGE))
        for p in PACKAGE.rglob("*.py")
        if p.name not in ("__init__.py", "__main__.py")
        and not (p.parent.name == "cli" and p.stem in command_modules)
        and p.stem not in words
    )
    assert not missing, f"modules docs/architecture.md does not place: {missing}"


def test_every_module_the_doc_names_exists():
    doc = DOC.read_text(encoding="utf-8")
    stems = {p.stem for p in PACKAGE.rglob("*.py")}
    named = {
        Path(m).stem
        for m in re.findall(r"`([a-z_/]*[a-z_0-9]+\.py)`", doc)
        if not m.startswith(("tests/", "bench/"))
    }
    assert named <= stems, f"docs/architecture.md names missing modules: {sorted(named - stems)}"
