"""hsa_cli.cli.progress: plain lines off a terminal, a bar on one, nothing when quiet."""

from __future__ import annotations

import io
import math

import pytest

from hsa_cli.cli.progress import (
    RunProgress,
    check_quiet_verbose,
    hms,
    human_duration,
    progress_for,
)
from hsa_cli.errors import InputError


class Wall:
    """A wall clock the test moves."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Pipe(io.StringIO):
    def isatty(self) -> bool:
        return False


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_durations_for_people_and_clocks():
    assert hms(3725) == "1:02:05" and hms(math.nan) == "-" and hms(-3) == "0:00:00"
    assert human_duration(12000) == "3 h 20 min"
    assert human_duration(1477.3) == "24 min 37 s"
    assert human_duration(69) == "1 min 9 s" and human_duration(120) == "2 min"
    assert human_duration(45) == "45 s" and human_duration(2.84) == "2.8 s"
    assert human_duration(7200) == "2 h"


def test_lines_every_ten_percent_whole_lines_with_done_elapsed_and_eta():
    wall, out = Wall(), Pipe()
    with RunProgress("sweep", 200, unit="states", stream=out, wall=wall) as p:
        assert p.mode == "lines"  # not a terminal
        for k in range(200):
            wall.t += 0.01  # 2 s in all: the interval never triggers, the percent steps do
            p.update(done=k + 1, status=f"settled {k + 1}")
    lines = out.getvalue().splitlines()
    assert out.getvalue().endswith("\n")
    assert len(lines) == 10  # 10 %, 20 %, ... 100 %, no extra line at the end
    assert lines[0].startswith("sweep: 20/200 states (10%)  elapsed 0:00:00  ETA 0:00:02")
    assert lines[-1].startswith("sweep: 200/200 states (100%)") and "settled 200" in lines[-1]
    assert all("\r" not in line and "\x1b" not in line for line in lines)


def test_lines_every_interval_when_the_percent_moves_slowly():
    wall, out = Wall(), Pipe()
    p = RunProgress("play composite", 1000.0, unit="s", stream=out, wall=wall, interval_s=10.0)
    p.start()
    for i in range(1, 31):  # 30 s of wall time, 1 % per 3 s
        wall.t += 1.0
        p.update(done=i / 3 * 10)
    assert len(out.getvalue().splitlines()) == 3  # at 10, 20 and 30 s
    first = out.getvalue().splitlines()[0]
    # 33 s of 1000 s done in 10 s of wall time: 290 s to go
    assert first.startswith("play composite: 0:00:33/0:16:40 (3%)  elapsed 0:00:10  ETA 0:04:50")
    p.close()  # the last line says where it ended
    assert out.getvalue().splitlines()[-1].startswith("play composite: 0:01:40/0:16:40 (10%)")


def test_unknown_total_shows_done_and_elapsed_only():
    wall, out = Wall(), Pipe()
    with RunProgress("log", None, unit="frames", stream=out, wall=wall) as p:
        wall.t += 11
        p.update(done=1320)
    line = out.getvalue().splitlines()[0]
    assert line == "log: 1,320 frames  elapsed 0:00:11"


def test_info_and_detail_lines_and_quiet():
    out = Pipe()
    with RunProgress("x", 10, stream=out, verbose=False) as p:
        p.info("notice: a")
        p.detail("per state")
    assert "notice: a" in out.getvalue() and "per state" not in out.getvalue()
    out = Pipe()
    with RunProgress("x", 10, stream=out, verbose=True) as p:
        p.detail("per state")
    assert "per state\n" in out.getvalue()
    out = Pipe()
    with progress_for("x", 10, quiet=True, stream=out) as p:
        p.update(done=10)
        p.info("notice")
    assert out.getvalue() == "" and p.mode == "off"
    with progress_for("x", 10, json_out=True, stream=out) as p:
        p.update(done=5)
    assert out.getvalue() == ""


def test_bar_on_a_terminal():
    wall, out = Wall(), Tty()
    with RunProgress("sweep", 4, unit="states", stream=out, wall=wall) as p:
        assert p.mode == "bar"
        for k in range(4):
            wall.t += 1.0
            p.update(done=k + 1, status="settled")
        p.info("a notice above the bar")
    text = out.getvalue()
    assert "4/4 states" in text and "a notice above the bar" in text and "sweep" in text


def test_quiet_and_verbose_together_and_bad_mode():
    check_quiet_verbose(True, False)
    with pytest.raises(InputError, match="-q/--quiet and -v/--verbose"):
        check_quiet_verbose(True, True)
    with pytest.raises(InputError, match="progress mode"):
        RunProgress("x", 1, mode="fancy")
