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
        assert listed == own, f"COMMANDS[{name!r}] should read {own!r}"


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
