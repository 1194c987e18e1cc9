"""CLI-wide conventions: one-line parse errors, no <bool> placeholders, help everywhere."""

from __future__ import annotations

import subprocess
import sys

import pytest
import typer
from typer.testing import CliRunner

from hsa_cli.cli.app import app

runner = CliRunner()


def _all_commands() -> list[list[str]]:
    out: list[list[str]] = []

    def walk(cmd, path):
        subs = getattr(cmd, "commands", None)
        if subs:
            for name, sub in subs.items():
                walk(sub, [*path, name])
        else:
            out.append(path)

    walk(typer.main.get_command(app), [])
    return out


@pytest.mark.parametrize(
    "argv",
    [["move", "--bogus"], ["move", "1", "2"], ["predict", "x", "0", "0", "0"], ["nosuchcommand"]],
)
def test_parse_errors_are_one_line(argv: list[str]) -> None:
    res = runner.invoke(app, argv)
    assert res.exit_code == 2
    text = (res.stderr or res.output).strip()
    assert len(text.splitlines()) == 1, text
    assert text.startswith("error: ")
    assert "╭" not in text and "Usage:" not in text


def test_parse_error_from_console_script() -> None:
    p = subprocess.run(
        [sys.executable, "-m", "hsa_cli", "move", "--bogus"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2
    assert p.stderr.strip() == "error: No such option: --bogus (see 'hsa move --help')"


def test_every_option_has_help_and_flags_no_bool_placeholder() -> None:
    commands = _all_commands()
    assert len(commands) > 15
    for path in commands:
        res = runner.invoke(app, [*path, "--help"], terminal_width=200)
        assert res.exit_code == 0, (path, res.output)
        assert "<bool>" not in res.output, path
        cmd = typer.main.get_command(app)
        for name in path:
            cmd = cmd.commands[name]
        for param in cmd.params:
            if param.param_type_name == "option":
                assert (param.help or "").strip(), (path, param.name)


def test_root_listing_matches_each_commands_own_help() -> None:
    """`hsa --help` lists commands from a table (modules load lazily): keep it true."""
    import inspect

    from hsa_cli.cli.app import COMMANDS, load_command

    for name, (_, listed) in COMMANDS.items():
        cmd = load_command(name)
        own = inspect.cleandoc(cmd.short_help or cmd.help or "").split("\n\n")[0]
        # a docstring wraps its lines; the listing is one line (a newline in it would show
        # as a line break in `hsa --help`)
        own = " ".join(own.split())
        assert "\n" not in listed and listed == own, f"COMMANDS[{name!r}] should read {own!r}"


def test_root_help_imports_no_command_module() -> None:
    code = (
        "import sys; from hsa_cli.cli.app import main; sys.argv = ['hsa', '--help']\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "heavy = sorted(m for m in sys.modules if m.startswith(('hsa_cli.cli.', 'numpy', "
        "'scipy', 'mcap')) and m not in ('hsa_cli.cli.app',))\n"
        "print('HEAVY', heavy)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "HEAVY []" in p.stdout, p.stdout[-500:] + p.stderr[-2000:]


def test_predict_json_start_up_loads_no_pydantic_table_or_help_formatter() -> None:
    """What `hsa predict ... --json` must not pay for at start-up (issue 16, bench/
    bench_startup.py): typer 0.29+'s pydantic parameter conversion (~150 ms, hence the
    bound in pyproject), rich's table (only the table output needs it), typer's rich help
    formatter (markdown, tracebacks) and the heavy libraries of other commands."""
    code = (
        "import sys; from hsa_cli.cli.app import main\n"
        "sys.argv = ['hsa', 'predict', '0', '90', '180', '45', '--json']\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "heavy = ('pydantic', 'rich.table', 'typer.rich_utils', 'scipy', 'mcap', 'tomlkit')\n"
        "print('LOADED', sorted(m for m in heavy if m in sys.modules))"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    assert '"position_mm"' in p.stdout
    assert p.stdout.strip().splitlines()[-1] == "LOADED []", p.stdout[-300:]


def _run_code(code: str) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    return p


HELP = (
    "import sys; from hsa_cli.cli.app import main\n"
    "sys.argv = ['hsa', *{argv!r}]\n"
    "try:\n    main()\nexcept SystemExit:\n    pass\n"
    "print('LOADED', sorted(m for m in ('rich.markdown', 'rich.traceback') if m in sys.modules))"
)


@pytest.mark.parametrize("argv", [["--help"], ["predict", "--help"], ["fit", "-h"], []])
def test_help_defers_markdown_and_tracebacks_and_reads_the_same(argv: list[str]) -> None:
    """typer's help formatter is imported with rich.markdown / rich.traceback deferred
    (half of `hsa --help`'s start-up); the help is the same as with both imported first."""
    fast = _run_code(HELP.format(argv=argv))
    out, loaded = fast.stdout.rsplit("LOADED", 1)
    assert loaded.strip() == "[]"
    assert "Usage: hsa" in out
    full = _run_code("import rich.markdown, rich.traceback\n" + HELP.format(argv=argv))
    assert full.stdout.rsplit("LOADED", 1)[0] == out


def test_deferred_help_classes_load_the_real_ones_when_used() -> None:
    code = (
        "import sys\n"
        "from hsa_cli.cli.app import import_help_formatter\n"
        "import_help_formatter()\n"
        "import typer.rich_utils as ru\n"
        "assert 'rich.markdown' not in sys.modules and 'rich.traceback' not in sys.modules\n"
        "md = ru.Markdown('*x*')\n"
        "import rich.markdown, rich.traceback\n"
        "assert type(md) is rich.markdown.Markdown and isinstance(md, ru.Markdown)\n"
        "try:\n    1 / 0\nexcept ZeroDivisionError as e:\n"
        "    tb = ru.Traceback.from_exception(type(e), e, e.__traceback__)\n"
        "assert type(tb) is rich.traceback.Traceback\n"
        "print('OK')"
    )
    assert _run_code(code).stdout.strip() == "OK"


def test_command_help_paragraphs_wrap_to_the_terminal_not_to_the_docstring():
    """A docstring's own line breaks used to survive into the help and fold again at 80
    columns (`hsa merge --help` showed one-word lines). Lists stay as written."""
    from hsa_cli.cli.app import unwrapped_help

    text = """First line.

    A paragraph wrapped
    in the source.

    - an item
    - another
    """
    assert unwrapped_help(text) == (
        "First line.\n\nA paragraph wrapped in the source.\n\n- an item\n- another"
    )
    for args in (["merge", "--help"], ["sweep", "--help"], ["mocap", "bodies", "--help"]):
        r = runner.invoke(app, args, terminal_width=80, env={"COLUMNS": "80"})
        assert r.exit_code == 0, r.output
        intro = r.stdout.split("╭")[0].splitlines()[3:]  # after the usage line
        words = [ln.split() for ln in intro if ln.strip()]
        assert all(len(w) > 2 for w in words[:-1]), (args, intro)  # no ragged short lines
