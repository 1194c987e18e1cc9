"""What the rich consoles print is the text given: a path is never rewritten (emoji codes)."""

from __future__ import annotations

from typer.testing import CliRunner

from hsa_cli.cli.app import app
from tests.recording.test_csv_table import make_recording

runner = CliRunner()


def test_a_path_with_an_emoji_code_is_printed_as_it_is(tmp_path):
    # rich's default turns ":smile:" into an emoji: `hsa info` then named a file that does
    # not exist ("run😄.mcap")
    p = make_recording(tmp_path / "run:smile:.mcap")
    res = runner.invoke(app, ["info", str(p)])
    assert res.exit_code == 0, res.output
    assert "run:smile:.mcap" in res.stdout
    assert "\N{SMILING FACE WITH OPEN MOUTH AND SMILING EYES}" not in res.stdout
