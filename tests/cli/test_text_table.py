"""hsa_cli.cli.text_table draws what rich's default Table draws (the oracle), keeps numbers
whole where rich would cut them, and boxes/styles by what the output stream can take."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from hsa_cli.cli.text_table import print_table, table_text

COLUMNS = [("quantity", "left"), ("A", "right"), ("B", "right")]
ROWS = [["theta (deg)", "0.00", "180.00"], ["length (mm)", "122.119", "144.439"]]


class AsciiOut(io.StringIO):
    encoding = "ascii"  # rich picks its ASCII box when the file's encoding is not UTF


def rich_text(columns, rows, title=None, *, width=200, ascii_only=False) -> str:
    t = Table(title=title)
    for header, justify in columns:
        t.add_column(header, justify=justify)
    for r in rows:
        t.add_row(*(escape(c) for c in r))  # plain text, as the text table takes it
    buf = AsciiOut() if ascii_only else io.StringIO()
    Console(file=buf, width=width, color_system=None, legacy_windows=False).print(t)
    return buf.getvalue().rstrip("\n")


@pytest.mark.parametrize(
    "title",
    [None, "Prediction (built-in; paper kinematics)", "x", "a title a bit longer than the table"],
)
def test_same_text_as_rich(title: str | None) -> None:
    assert table_text(COLUMNS, ROWS, title=title) == rich_text(COLUMNS, ROWS, title)


def test_same_text_as_rich_for_predicts_tables() -> None:
    cols = [("quantity", "left"), ("value", "right")]
    rows = [
        ["position x, y, z (mm)", "12.414, 20.928, 129.620"],
        ["within the fitted range", "unknown (no [range])"],
        ["empty", ""],
    ]
    title = "Arc and platform pose (frame B)"
    assert table_text(cols, rows, title=title) == rich_text(cols, rows, title)


def test_ascii_box_like_rich() -> None:
    assert table_text(COLUMNS, ROWS, title="t", unicode=False) == rich_text(
        COLUMNS, ROWS, "t", ascii_only=True
    )


def test_narrow_terminal_keeps_numbers_whole() -> None:
    # rich at 30 columns cuts "144.439" to "144.…"; the text table never cuts a cell
    squeezed = rich_text(COLUMNS, ROWS, width=30)
    assert "144.439" not in squeezed
    text = table_text(COLUMNS, ROWS)
    assert "144.439" in text and "122.119" in text


def test_styled_only_on_a_colour_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    class Tty(io.StringIO):
        encoding = "utf-8"

        def isatty(self) -> bool:
            return True

    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.setenv("TERM", "xterm")
    out = Tty()
    print_table(COLUMNS, ROWS, title="t", stream=out)
    first, _, rest = out.getvalue().partition("\n")
    assert first.startswith("\x1b[3m") and first.strip(" \x1b[3m0").endswith("t")
    assert "\x1b[1mquantity" in rest
    monkeypatch.setenv("NO_COLOR", "1")
    out = Tty()
    print_table(COLUMNS, ROWS, title="t", stream=out)
    assert "\x1b[" not in out.getvalue()
    plain = io.StringIO()  # not a terminal: no escapes
    print_table(COLUMNS, ROWS, title="t", stream=plain)
    assert "\x1b[" not in plain.getvalue()
    assert plain.getvalue() == table_text(COLUMNS, ROWS, title="t") + "\n"


def test_rows_must_match_columns() -> None:
    with pytest.raises(ValueError, match="one cell per column"):
        table_text(COLUMNS, [["only one"]])


def test_predict_imports_no_rich() -> None:
    # the point of the module: `hsa predict`'s table path loads no rich module
    code = (
        "import sys, runpy\n"
        "sys.argv = ['hsa', 'predict', '0', '90', '180', '45']\n"
        "try:\n    runpy.run_module('hsa_cli', run_name='__main__')\n"
        "except SystemExit as e:\n    assert not e.code, e.code\n"
        "print(sorted(m for m in sys.modules if m == 'rich' or m.startswith('rich.')),"
        " file=sys.stderr)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "Prediction (" in r.stdout and "┏" in r.stdout
    assert r.stderr.strip().splitlines()[-1] == "[]"
