"""hsa_cli.inputs: the CSVs of `hsa predict -i` and `hsa fit hsa-length` are opened like
recordings: a FIFO, a device, bytes that are not text, an over-long line or a malformed CSV
give one line and exit 2, never a hang or a traceback."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.errors import InputError
from hsa_cli.inputs import csv_rows
from tests.cli.test_fit import write_instron

runner = CliRunner()
THETA = "theta_A_deg,theta_B_deg,theta_C_deg,theta_D_deg"


def hsa(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    # a real process: a FIFO that hangs the command shows as a timeout, not a stuck suite
    return subprocess.run(
        [sys.executable, "-m", "hsa_cli", *args], capture_output=True, text=True, timeout=timeout
    )


def test_csv_rows_reads_a_bom_crlf_and_short_rows(tmp_path):
    p = tmp_path / "t.csv"
    p.write_bytes(b"\xef\xbb\xbf a ,b\r\n1,2\r\n\r\n3\r\n")
    with csv_rows(p, "a table") as (header, rows):
        assert header == ["a", "b"]
        assert list(rows) == [(2, {"a": "1", "b": "2"}), (4, {"a": "3", "b": ""})]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (THETA.encode() + b"\n1,2,3,\xff\n", "line 2 is not UTF-8 text"),
        (THETA.encode() + b'\n"1,2,3,4\n', "malformed CSV"),
        (THETA.encode() + b"\n" + b"1" * 70_000 + b"\n", "line 2 is longer than 65,536 bytes"),
    ],
)
def test_predict_input_bad_bytes_are_one_line(tmp_path, content, message):
    p = tmp_path / "angles.csv"
    p.write_bytes(content)
    r = runner.invoke(app, ["predict", "-i", str(p)])
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_predict_input_still_reads_a_good_file(tmp_path):
    p = tmp_path / "angles.csv"
    p.write_text(f"{THETA},note\n0,90,180,45,x\n10,10,10,10,y\n", encoding="utf-8")
    out = tmp_path / "pred.csv"
    r = runner.invoke(app, ["predict", "-i", str(p), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert len(out.read_text().splitlines()) == 3


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")
@pytest.mark.parametrize("command", [["predict", "-i"], ["fit", "hsa-length"]])
def test_a_fifo_is_refused_at_once(tmp_path, command):
    fifo = tmp_path / "angles.csv"
    os.mkfifo(fifo)
    r = hsa(*command, str(fifo), timeout=30)  # before: blocked in open() until killed
    assert r.returncode == 2, r.stderr
    assert "is a named pipe (FIFO), not a regular file" in r.stderr
    assert "Traceback" not in r.stderr


def test_fit_hsa_length_not_text_is_one_line(tmp_path):
    p = write_instron(tmp_path / "instron.csv")
    p.write_bytes(p.read_bytes() + b"1.0,30,\xff\xfe,0.5\n")
    r = runner.invoke(app, ["fit", "hsa-length", str(p)])
    assert r.exit_code == 2, r.output
    assert "is not UTF-8 text" in r.output and "Traceback" not in r.output


def test_fit_hsa_length_reads_the_same_numbers(tmp_path):
    from hsa_cli.instron import read_instron_csv

    p = write_instron(tmp_path / "instron.csv")
    angle, x, force, col = read_instron_csv(p)
    raw = np.loadtxt(p, delimiter=",", skiprows=1)
    assert col == "displacement_mm"
    np.testing.assert_array_equal(np.column_stack([angle, x, force]), raw[:, 1:])


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="no such file"), csv_rows(tmp_path / "nope.csv", "x"):
        pass
