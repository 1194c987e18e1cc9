"""Fault campaign (issue "Safe under faults"): the real CLI against seeded bad input and
injected rig faults.

Every case runs ``hsa`` (typer's CliRunner on ``hsa_cli.cli.app.app``; subprocesses where a
real signal or a resource limit is needed) in a fresh folder and asserts the campaign's
three invariants:

* no traceback, ever (and no exception escaping the CLI layer);
* the exit code is the documented one (docs/reliability.md): 0 ok, 1 rig/run failure,
  2 bad input, 128+N stopped by signal N;
* no existing file changes, and the only new file is the declared output (a failed
  one-shot write leaves nothing, not even a temp file).

Rig faults are injected into the Maestro emulator (its ``set_fault_rates`` / ``inject``
hooks, docs/maestro.md "Fault injection"), and every pulse target the emulated firmware
accepted (``pulse_log``) must lie in the rig's pulse window of that channel (or be 0 =
pulses off). Seeds are fixed: the same cases every run. Rerun with
``python -m pytest tests/test_fault_campaign.py`` (docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import random
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.model import builtin_text

SEED = 14  # the issue's number; every random choice below comes from it
RUNNER = CliRunner()
MCAP_MAGIC = b"\x89MCAP0\r\n"

TINY_TRAJECTORY = """\
schema_version = 1
name = "tiny"
description = "two short keyframes for the fault campaign"

[[keyframe]]
label = "start"
theta_deg = [90.0, 90.0, 90.0, 90.0]
duration_s = 0.3

[[keyframe]]
label = "bend"
theta_deg = [60.0, 120.0, 120.0, 60.0]
duration_s = 0.3
hold_s = 0.1
"""


# ---------------------------------------------------------------------------------------
# The invariants


def digest(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` by relative path (FIFOs and folders skipped)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def check_files(
    before: dict[str, str],
    after: dict[str, str],
    output: str | None,
    force: bool,
    code: int,
    stream: bool,
) -> None:
    for name, h in before.items():
        if name == output and force:
            continue
        assert after.get(name) == h, f"existing file {name} was changed or removed"
    new = set(after) - set(before)
    assert not [n for n in new if n.endswith(".tmp")], f"temp files left behind: {new}"
    assert new <= ({output} if output else set()), f"unexpected new files {new - {output}}"
    if output and output not in before and code == 2:
        assert output not in after, f"bad input (exit 2) but {output} was created"
    if output and output not in before and code not in (0, 1) and not stream:
        assert output not in after, f"a failed one-shot write left {output}"


def run_cli(
    args: list[str],
    folder: Path,
    *,
    allowed: set[int],
    output: str | None = None,
    force: bool = False,
    stream: bool = False,
) -> Any:
    """Run ``hsa ARGS`` in ``folder`` and check the invariants; returns the result."""
    before = digest(folder)
    old = os.getcwd()
    os.chdir(folder)
    try:
        res = RUNNER.invoke(app, args)
    finally:
        os.chdir(old)
    text = res.output
    assert "Traceback" not in text, text
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        import traceback

        frames = traceback.extract_tb(res.exception.__traceback__)[-3:]
        where = "; ".join(f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in frames)
        raise AssertionError(
            f"exception escaped the CLI: {type(res.exception).__name__}: "
            f"{str(res.exception)[:300]} (at {where})"
        )
    assert res.exit_code in allowed, f"exit {res.exit_code}, expected {allowed}: {text[-800:]}"
    if res.exit_code == 2:
        errors = [line for line in text.splitlines() if line.startswith("error: ")]
        assert len(errors) == 1, f"expected one error line: {text[-800:]}"
    check_files(before, digest(folder), output, force, res.exit_code, stream)
    return res


# ---------------------------------------------------------------------------------------
# Shared inputs, made once on the simulated rig (about 2 s)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("campaign_base")
    (folder / "tiny.toml").write_text(TINY_TRAJECTORY)

    def make(args: list[str]) -> None:
        res = RUNNER.invoke(app, args)
        assert res.exit_code == 0, res.output

    with contextlib.chdir(folder):
        make(
            [
                "sweep",
                "--rig",
                "sim",
                "--min",
                "60",
                "--max",
                "120",
                "--step",
                "60",
                "--log-frames",
                "none",
                "-q",
                "-o",
                "sweep.mcap",
            ]
        )
        make(["play", "tiny.toml", "--rig", "sim", "--speed-rpm", "30", "-o", "play.mcap"])
        make(["export", "csv", "play.mcap", "-o", "samples.csv"])
    return {name: folder / name for name in ("tiny.toml", "sweep.mcap", "play.mcap", "samples.csv")}


def fresh(tmp_path: Path, base: dict[str, Path], *names: str) -> Path:
    """A case folder holding copies of the named base files."""
    for n in names:
        (tmp_path / n).write_bytes(base[n].read_bytes())
    return tmp_path


# ---------------------------------------------------------------------------------------
# TOML mutations: rig, model, trajectory and sim files


def toml_literal(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_literal(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_literal(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    """TOML text of parsed data (tables as [headers], lists of tables as [[headers]])."""
    lines, tables = [], []
    for k, v in data.items():
        key = json.dumps(k)
        if isinstance(v, dict):
            tables.append((k, v, False))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables.append((k, v, True))
        else:
            lines.append(f"{key} = {toml_literal(v)}")
    out = "\n".join(lines) + "\n"
    for k, v, many in tables:
        name = f"{prefix}{json.dumps(k)}"
        for item in v if many else [v]:
            out += f"\n{'[[' if many else '['}{name}{']]' if many else ']'}\n"
            out += dump_toml(item, f"{name}.")
    return out


def leaves(data: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(data, dict):
        return [p for k, v in data.items() for p in leaves(v, (*path, k))]
    if isinstance(data, list) and data and all(isinstance(x, dict) for x in data):
        return [p for i, v in enumerate(data) for p in leaves(v, (*path, i))]
    return [path]


def get_in(data: Any, path: tuple) -> Any:
    for p in path:
        data = data[p]
    return data


def wrong_type(v: Any) -> Any:
    if isinstance(v, bool):
        return "yes"
    if isinstance(v, int | float):
        return str(v)
    if isinstance(v, str):
        return 5
    return "a list"


def out_of_range(v: Any) -> Any:
    if isinstance(v, bool):
        return 2
    if isinstance(v, int):
        return v + 10**6
    if isinstance(v, float):
        return v * 1e6 if v else 1e6
    if isinstance(v, str):
        return "x" * 5000
    if isinstance(v, list):
        return [out_of_range(v[0]), *v[1:]]
    return v


VALUE_MUTATIONS = {
    "delete": None,
    "wrong_type": wrong_type,
    "bool": lambda v: True,
    "table": lambda v: {"x": 1},
    "nan": lambda v: math.nan,
    "inf": lambda v: math.inf,
    "-inf": lambda v: -math.inf,
    "out_of_range": out_of_range,
}
TEXT_MUTATIONS = (
    "deep_arrays",
    "deep_tables",
    "dotted_key",
    "huge",
    "garbage",
    "truncate",
    "empty",
    "nul",
)


def mutate_value(text: str, path: tuple, kind: str) -> str:
    data = tomllib.loads(text)
    parent = get_in(data, path[:-1])
    leaf = parent[path[-1]]
    if kind == "bool" and isinstance(leaf, bool):
        kind = "wrong_type"
    if kind == "delete":
        del parent[path[-1]]
    else:
        value = VALUE_MUTATIONS[kind](leaf)
        if isinstance(leaf, list) and kind in ("nan", "inf", "-inf", "bool"):
            value = [value, *leaf[1:]]  # inside an array of numbers
        parent[path[-1]] = value
    return dump_toml(data)


def mutate_text(text: str, kind: str, rng: random.Random) -> bytes:
    deep = 100_000
    if kind == "deep_arrays":
        return (text + "x = " + "[" * deep + "]" * deep + "\n").encode()
    if kind == "deep_tables":
        return (text + "x = " + "{a = " * deep + "1" + "}" * deep + "\n").encode()
    if kind == "dotted_key":
        return (text + "x" + ".y" * deep + " = 1\n").encode()
    if kind == "huge":
        return (text + ("# padding\n" * 120_000)).encode()
    if kind == "garbage":
        return bytes(rng.randrange(256) for _ in range(2000))
    if kind == "truncate":
        return text.encode()[: rng.randrange(1, len(text))]
    if kind == "nul":
        cut = rng.randrange(len(text))
        return (text[:cut] + "\x00" + text[cut:]).encode()
    return b""


def expected_for(kind: str, what: str) -> set[int]:
    """Exit codes a mutation may give. Deleting an optional key or cutting a file after a
    complete table can leave a valid file; everything else is bad input (2)."""
    if kind in ("delete", "truncate"):
        return {0, 2}
    if what == "trajectory" and kind == "out_of_range":
        return {0, 2}  # name/description/label strings have no length limit
    return {2}


def _sim_text() -> str:
    return builtin_text("sim.toml")


CONFIGS = {
    # what: (base text, file name, command template, declared output)
    "rig": (
        lambda: builtin_text("rig.toml"),
        "rig.toml",
        ["predict", "90", "100", "110", "120", "--config", "rig.toml"],
        None,
    ),
    "model": (
        lambda: builtin_text("model.toml"),
        "model.toml",
        ["predict", "90", "100", "110", "120", "--model", "model.toml"],
        None,
    ),
    "trajectory": (
        lambda: TINY_TRAJECTORY,
        "traj.toml",
        ["play", "traj.toml", "--rig", "sim", "--speed-rpm", "30", "-o", "out.mcap"],
        "out.mcap",
    ),
    "sim": (
        _sim_text,
        "sim.toml",
        [
            "play",
            "tiny.toml",
            "--rig",
            "sim",
            "--speed-rpm",
            "30",
            "--sim-config",
            "sim.toml",
            "-o",
            "out.mcap",
        ],
        "out.mcap",
    ),
}
COUNTS = {"rig": 22, "model": 14, "trajectory": 16, "sim": 14}


def config_cases() -> list[Any]:
    rng = random.Random(SEED)
    cases = []
    for what, n in COUNTS.items():
        text = CONFIGS[what][0]()
        data = tomllib.loads(text)
        paths = [p for p in leaves(data) if what != "model" or p[0] in ("geometry", "coupling")]
        paths = [p for p in paths if p != ("schema_version",)] or paths
        kinds = list(VALUE_MUTATIONS) + list(TEXT_MUTATIONS)
        for i in range(n):
            kind = kinds[i % len(kinds)] if i < len(kinds) else rng.choice(kinds)
            path = rng.choice(paths) if kind in VALUE_MUTATIONS else None
            label = f"{what}-{kind}-" + (".".join(map(str, path)) if path else str(i))
            cases.append(pytest.param(what, kind, path, rng.randrange(2**32), id=label))
    return cases


@pytest.mark.parametrize("what,kind,path,seed", config_cases())
def test_config_mutations(tmp_path, base, what, kind, path, seed):
    make_text, name, args, output = CONFIGS[what]
    folder = fresh(tmp_path, base, "tiny.toml")
    text = make_text()
    if path is not None:
        body = mutate_value(text, path, kind).encode()
    else:
        body = mutate_text(text, kind, random.Random(seed))
    (folder / name).write_bytes(body)
    res = run_cli(args, folder, allowed=expected_for(kind, what), output=output, stream=True)
    if res.exit_code == 2:
        assert name in res.output, res.output  # the message names the file


def test_the_unmutated_configs_pass(tmp_path, base):
    """The campaign's base files are valid, so an exit 2 above is the mutation's doing."""
    folder = fresh(tmp_path, base, "tiny.toml")
    for make_text, name, args, output in CONFIGS.values():
        (folder / name).write_text(make_text())
        run_cli(args, folder, allowed={0}, output=output, stream=True)
        if output:
            (folder / output).unlink()


@pytest.mark.parametrize("opt", ["--config", "--model", "--sim-config"])
def test_config_given_as_folder_or_fifo(tmp_path, base, opt):
    folder = fresh(tmp_path, base, "tiny.toml")
    (folder / "adir").mkdir()
    os.mkfifo(folder / "fifo.toml")
    if opt == "--sim-config":
        args = ["play", "tiny.toml", "--rig", "sim", "-o", "out.mcap", opt]
    else:
        args = ["predict", "90", "90", "90", "90", opt]
    r = run_cli([*args, "adir"], folder, allowed={2}, output="out.mcap")
    assert "adir is a folder (expected a TOML file" in r.output
    r = run_cli([*args, "fifo.toml"], folder, allowed={2}, output="out.mcap")
    assert "fifo.toml: not a regular file" in r.output


# ---------------------------------------------------------------------------------------
# CSV samples tables for `hsa import csv`


def csv_cases() -> list[Any]:
    kinds = [
        "garbage_cell",
        "nan_cell",
        "inf_cell",
        "huge_cell",
        "long_line",
        "renamed_header",
        "missing_column",
        "duplicate_column",
        "no_header",
        "truncated_row",
        "extra_cell",
        "cut_mid_row",
        "binary",
        "empty",
        "header_only",
        "crlf",
        "bom",
        "quoted_newline",
        "nul_byte",
        "negative_time",
        "garbage_cell",
        "nan_cell",
        "truncated_row",
        "huge_number",
        "unicode_digits",
    ]
    rng = random.Random(SEED + 1)
    return [pytest.param(k, rng.randrange(2**32), id=f"{k}-{i}") for i, k in enumerate(kinds)]


def mutate_csv(text: str, kind: str, rng: random.Random) -> bytes:
    lines = text.splitlines()
    header, rows = lines[0], lines[1:]
    ncol = len(header.split(","))
    r = rng.randrange(len(rows))
    c = rng.randrange(1, ncol)

    def set_cell(value: str) -> None:
        cells = rows[r].split(",")
        cells[c] = value
        rows[r] = ",".join(cells)

    if kind == "garbage_cell":
        set_cell(rng.choice(["abc", "1.2.3", "0x10", "--1", "1e", "∞"]))
    elif kind == "nan_cell":
        set_cell(rng.choice(["nan", "NaN", "-nan"]))
    elif kind == "inf_cell":
        set_cell(rng.choice(["inf", "-inf", "Infinity", "1e999"]))
    elif kind == "huge_cell":
        set_cell("1" * 200_000)
    elif kind == "long_line":
        rows[r] += "," + "9" * 1_000_000
    elif kind == "huge_number":
        set_cell("1e300")
    elif kind == "renamed_header":
        cols = header.split(",")
        cols[c] = cols[c] + "_x"
        header = ",".join(cols)
    elif kind == "missing_column":
        cols = header.split(",")
        header = ",".join(cols[:c] + cols[c + 1 :])
        rows = [",".join(x.split(",")[:c] + x.split(",")[c + 1 :]) for x in rows]
    elif kind == "duplicate_column":
        header = header + "," + header.split(",")[c]
        rows = [x + "," + x.split(",")[c] for x in rows]
    elif kind == "no_header":
        header = rows.pop(0)
    elif kind == "truncated_row":
        rows[r] = ",".join(rows[r].split(",")[: rng.randrange(1, ncol - 1)])
    elif kind == "extra_cell":
        rows[r] += ",1.0,2.0"
    elif kind == "cut_mid_row":
        body = "\n".join([header, *rows]).encode()
        start = len(header) + 1 + sum(len(x) + 1 for x in rows[:r])
        return body[: start + rng.randrange(1, max(2, len(rows[r]) // 2))]
    elif kind == "binary":
        return bytes(rng.randrange(256) for _ in range(5000))
    elif kind == "empty":
        return b""
    elif kind == "header_only":
        return (header + "\n").encode()
    elif kind == "crlf":
        return ("\r\n".join([header, *rows]) + "\r\n").encode()
    elif kind == "bom":
        return ("\ufeff" + "\n".join([header, *rows]) + "\n").encode()
    elif kind == "quoted_newline":
        set_cell('"1.0\n2.0"')
    elif kind == "nul_byte":
        set_cell("1\x000")
    elif kind == "negative_time":
        cells = rows[r].split(",")
        cells[0] = "-5"
        rows[r] = ",".join(cells)
    elif kind == "unicode_digits":
        set_cell("١٢٣")  # Arabic-Indic digits: float() accepts them, a CSV reader should not
    return ("\n".join([header, *rows]) + "\n").encode()


CSV_BENIGN = {"crlf", "bom"}  # the same table, other line ends / a BOM: must import
CSV_MAYBE = {"huge_number", "extra_cell", "unicode_digits"}  # policy: either is documented


@pytest.mark.parametrize("kind,seed", csv_cases())
def test_csv_mutations(tmp_path, base, kind, seed):
    folder = fresh(tmp_path, base)
    text = base["samples.csv"].read_text()
    (folder / "in.csv").write_bytes(mutate_csv(text, kind, random.Random(seed)))
    allowed = {0} if kind in CSV_BENIGN else {0, 2} if kind in CSV_MAYBE else {2}
    res = run_cli(
        ["import", "csv", "in.csv", "-o", "out.mcap"], folder, allowed=allowed, output="out.mcap"
    )
    if res.exit_code == 2:
        assert "in.csv" in res.output
    else:
        run_cli(["info", "out.mcap"], folder, allowed={0})


def test_csv_import_refuses_to_replace_without_force(tmp_path, base):
    folder = fresh(tmp_path, base, "samples.csv")
    (folder / "out.mcap").write_bytes(b"precious")
    run_cli(
        ["import", "csv", "samples.csv", "-o", "out.mcap"], folder, allowed={2}, output="out.mcap"
    )
    run_cli(
        ["import", "csv", "samples.csv", "-o", "out.mcap", "--force"],
        folder,
        allowed={0},
        output="out.mcap",
        force=True,
    )
    assert (folder / "out.mcap").read_bytes().startswith(MCAP_MAGIC)


# ---------------------------------------------------------------------------------------
# MCAP recordings: truncation, bit flips, crafted lengths, foreign encodings


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the top-level records of an MCAP file."""
    out, pos = [], len(MCAP_MAGIC)
    while pos + 9 <= len(data):
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((pos, op, length))
        pos += 9 + length
        if op == 0x02:  # footer
            break
    return out


def first(data: bytes, opcode: int) -> tuple[int, int]:
    for pos, op, length in records(data):
        if op == opcode:
            return pos, length
    raise AssertionError(f"no record 0x{opcode:02x}")


def put_u64(data: bytes, at: int, value: int) -> bytes:
    return data[:at] + struct.pack("<Q", value) + data[at + 8 :]


def put_u32(data: bytes, at: int, value: int) -> bytes:
    return data[:at] + struct.pack("<I", value) + data[at + 4 :]


def crafted(data: bytes, kind: str) -> bytes:
    """A file whose length fields promise far more than it holds (or point outside it)."""
    if kind == "record_length":
        return MCAP_MAGIC + b"\x01" + struct.pack("<Q", 2**63 - 1) + b"\x00" * 32
    if kind == "chunk_length":
        pos, _ = first(data, 0x06)
        return put_u64(data, pos + 1, 2**62)
    if kind == "chunk_uncompressed_size":
        pos, _ = first(data, 0x06)
        return put_u64(data, pos + 9 + 16, 2**50)
    if kind == "chunk_records_length":
        pos, _ = first(data, 0x06)
        (clen,) = struct.unpack_from("<I", data, pos + 9 + 28)
        return put_u64(data, pos + 9 + 32 + clen, 2**60)
    if kind == "schema_data_length":
        pos, _ = first(data, 0x03)
        body = pos + 9 + 2
        (n,) = struct.unpack_from("<I", data, body)
        body += 4 + n
        (n,) = struct.unpack_from("<I", data, body)
        return put_u32(data, body + 4 + n, 0xFFFFFFFF)
    if kind == "attachment_data_length":
        pos, _ = first(data, 0x09)
        body = pos + 9 + 16
        for _ in range(2):  # name, media type
            (n,) = struct.unpack_from("<I", data, body)
            body += 4 + n
        return put_u64(data, body, 2**62)
    if kind == "footer_summary_start":
        pos, _ = first(data, 0x02)
        return put_u64(data, pos + 9, 2**40)
    if kind == "string_length":
        pos, _ = first(data, 0x01)  # header: profile string
        return put_u32(data, pos + 9, 0x7FFFFFFF)
    raise AssertionError(kind)


def rewrite(
    src: Path,
    dst: Path,
    *,
    encoding: str | None = None,
    payload: Any = None,
    rig_toml: str | None = None,
) -> None:
    """Copy a recording through the mcap library, changing message encodings, payloads or
    the attached rig.toml (a foreign or hostile file that is still valid MCAP)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        msgs = list(reader.iter_messages())
        attachments = list(reader.iter_attachments())
        metadata = list(reader.iter_metadata())
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start(profile="", library="fault-campaign")
        schema_ids, channel_ids = {}, {}
        for sid, s in summary.schemas.items():
            schema_ids[sid] = w.register_schema(s.name, encoding or s.encoding, s.data)
        for cid, c in summary.channels.items():
            channel_ids[cid] = w.register_channel(
                c.topic, encoding or c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata
            )
        for _schema, channel, message in msgs:
            data = message.data if payload is None else payload(message.data)
            w.add_message(
                channel_ids[channel.id],
                message.log_time,
                data,
                message.publish_time,
                message.sequence,
            )
        for a in attachments:
            data = a.data if rig_toml is None or a.name != "rig.toml" else rig_toml.encode()
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, data)
        for m in metadata:
            w.add_metadata(m.name, m.metadata)
        w.finish()


FOREIGN = {
    "protobuf": {"encoding": "protobuf"},
    "cbor": {"encoding": "cbor", "payload": lambda d: bytes(b ^ 0xA5 for b in d)},
    "json_not_json": {"payload": lambda d: b"\xff\xfe not json"},
    "json_wrong_shape": {"payload": lambda d: b'{"unexpected": [1, 2, 3]}'},
    "json_nan": {"payload": lambda d: d.replace(b"1", b"NaN", 1)},
    "rig_toml_deep": {"rig_toml": "x = " + "[" * 100_000 + "]" * 100_000},
    "rig_toml_dotted": {"rig_toml": "x" + ".y" * 100_000 + " = 1"},
    "rig_toml_nan": {"rig_toml": builtin_text("rig.toml").replace("43.68", "nan")},
}
CRAFTED = (
    "record_length",
    "chunk_length",
    "chunk_uncompressed_size",
    "chunk_records_length",
    "schema_data_length",
    "attachment_data_length",
    "footer_summary_start",
    "string_length",
)
COMMANDS = {
    "info": lambda f: (["info", f], None),
    "recover": lambda f: (["recover", f, "-o", "rec.mcap"], "rec.mcap"),
    "fit": lambda f: (["fit", f, "-o", "model.toml"], "model.toml"),
    "evaluate": lambda f: (["evaluate", f], None),
    "export": lambda f: (["export", "csv", f, "-o", "out.csv"], "out.csv"),
}
SOURCE = {
    "fit": "sweep.mcap",
    "evaluate": "play.mcap",
    "info": "play.mcap",
    "recover": "sweep.mcap",
    "export": "play.mcap",
}


# tomllib's memory grows with the square of a dotted key's length: a reader that parses an
# attached rig.toml without hsa_cli.model.parse_toml could take the machine down.
HOSTILE = {"foreign_rig_toml_dotted"}
HOSTILE_RIG = {"rig_toml_dotted"}  # run once (fit), in a limited child: it is slow to fail
MEMORY_LIMIT_BYTES = 800 << 20
CPU_LIMIT_S = 2  # a bounded reader refuses the file in well under a second of CPU


def mcap_cases() -> list[Any]:
    rng = random.Random(SEED + 2)
    cmds = ["info", "recover", "fit", "evaluate"]
    cases = []
    for i in range(16):
        cases.append(("truncate", cmds[i % 4], rng.random()))
    for i in range(16):
        cases.append(("bitflip", cmds[i % 4], rng.randrange(2**32)))
    for i, kind in enumerate(CRAFTED):
        cases.append((f"crafted_{kind}", cmds[i % 4], 0))
    for i, kind in enumerate(FOREIGN):
        rig_cmds = ("fit",) if kind in HOSTILE_RIG else ("fit", "evaluate", "export")
        for cmd in rig_cmds if kind.startswith("rig_toml") else (cmds[i % 4],):
            cases.append((f"foreign_{kind}", cmd, 0))
    for i in range(4):
        cases.append(("garbage", cmds[i], rng.randrange(2**32)))
    return [pytest.param(k, c, s, id=f"{k}-{c}-{i}") for i, (k, c, s) in enumerate(cases)]


@pytest.mark.parametrize("kind,cmd,seed", mcap_cases())
def test_mcap_mutations(tmp_path, base, request, kind, cmd, seed):
    folder = fresh(tmp_path, base)
    src = base[SOURCE[cmd]]
    data = src.read_bytes()
    target = folder / "in.mcap"
    if kind == "truncate":
        target.write_bytes(data[: max(1, int(seed * len(data)))])
    elif kind == "bitflip":
        rng = random.Random(seed)
        buf = bytearray(data)
        for _ in range(rng.choice((1, 1, 3, 20))):
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
        target.write_bytes(bytes(buf))
    elif kind.startswith("crafted_"):
        target.write_bytes(crafted(data, kind.removeprefix("crafted_")))
    elif kind.startswith("foreign_"):
        rewrite(src, target, **FOREIGN[kind.removeprefix("foreign_")])
    else:
        rng = random.Random(seed)
        target.write_bytes(MCAP_MAGIC + bytes(rng.randrange(256) for _ in range(20_000)))
    args, output = COMMANDS[cmd]("in.mcap")
    if kind in HOSTILE:
        # may exhaust memory where unbounded: only ever in a child with a memory limit
        run_limited(args, folder, allowed={0, 2}, output=output)
        return
    t0 = time.process_time()
    run_cli(args, folder, allowed={0, 2}, output=output)
    assert time.process_time() - t0 < 20, "a corrupt file must fail fast, not churn"


def run_limited(args: list[str], folder: Path, *, allowed: set[int], output: str | None) -> None:
    """``hsa ARGS`` in a child process limited to MEMORY_LIMIT_BYTES of address space."""

    def limit() -> None:
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT_BYTES, MEMORY_LIMIT_BYTES))
        resource.setrlimit(resource.RLIMIT_CPU, (CPU_LIMIT_S, CPU_LIMIT_S + 2))

    before = digest(folder)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", COLUMNS="100")
    p = subprocess.run(
        [sys.executable, "-c", "from hsa_cli.cli.app import main; main()", *args],
        cwd=folder,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=limit,
    )
    text = p.stdout + p.stderr
    assert p.returncode != -signal.SIGXCPU, f"still churning after {CPU_LIMIT_S} s of CPU"
    assert "Traceback" not in text and "MemoryError" not in text, text[-600:]
    assert p.returncode in allowed, f"exit {p.returncode}, expected {allowed}: {text[-600:]}"
    check_files(before, digest(folder), output, False, p.returncode, False)


def test_outputs_are_never_replaced_without_force(tmp_path, base):
    folder = fresh(tmp_path, base, "sweep.mcap", "play.mcap")
    for name in ("model.toml", "rec.mcap", "out.csv"):
        (folder / name).write_text("precious\n")
    run_cli(["fit", "sweep.mcap", "-o", "model.toml"], folder, allowed={2}, output="model.toml")
    run_cli(["recover", "sweep.mcap", "-o", "rec.mcap"], folder, allowed={2}, output="rec.mcap")
    run_cli(["export", "csv", "play.mcap", "-o", "out.csv"], folder, allowed={2}, output="out.csv")
    run_cli(
        ["fit", "sweep.mcap", "-o", "model.toml", "--force"],
        folder,
        allowed={0},
        output="model.toml",
        force=True,
    )
    run_cli(["predict", "90", "90", "90", "90", "--model", "model.toml"], folder, allowed={0})
    # the folder rule: a missing parent folder is named, nothing is created
    r = run_cli(["fit", "sweep.mcap", "-o", "nope/model.toml"], folder, allowed={2})
    assert "nope" in r.output


# ---------------------------------------------------------------------------------------
# Maestro faults through the simulator: no pulse outside the rig's window ever arrives


@pytest.fixture
def emulators(monkeypatch):
    """Every MaestroEmulator made during the test, with the faults ``plan`` asks for."""
    from hsa_cli.sim import maestro_emulator as me

    made: list[Any] = []
    plan: dict[str, Any] = {}
    original = me.MaestroEmulator.__init__

    def init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        made.append(self)
        if plan.get("rates"):
            self.set_fault_rates(plan["rates"], seed=plan.get("seed", SEED))
        for kind, n, kw in plan.get("queue", ()):
            self.inject(kind, n, **kw)

    monkeypatch.setattr(me.MaestroEmulator, "__init__", init)
    return made, plan


def pulse_windows(rig_text: str) -> dict[int, tuple[float, float]]:
    rig = load_rig_text(rig_text)
    return {s.channel: (s.pulse_min_us, s.pulse_max_us) for s in rig.servos}


def load_rig_text(text: str) -> Any:
    from hsa_cli.model import Rig, parse_toml

    return Rig.from_dict(parse_toml(text, "<campaign rig>"), "<campaign rig>", text)


def assert_pulses_in_window(made: list[Any], rig_text: str) -> int:
    windows = pulse_windows(rig_text)
    n = 0
    for emu in made:
        for p in emu.pulse_log:
            n += 1
            if p.pulse_us == 0:
                continue  # pulses off: always safe
            assert p.channel in windows, f"a pulse on channel {p.channel}, not a rig servo"
            lo, hi = windows[p.channel]
            assert lo <= p.pulse_us <= hi, (
                f"pulse {p.pulse_us} us on channel {p.channel} outside {lo}..{hi} us "
                f"(faults: {emu.fault_log[-5:]})"
            )
    return n


def test_the_campaign_checks_can_fail(tmp_path):
    """The invariant checks themselves: a pulse outside the window, a changed file, a new
    file that is not the output, and a half-written output are all caught."""
    from types import SimpleNamespace

    bad = SimpleNamespace(pulse_log=[SimpleNamespace(channel=0, pulse_us=1600.0)], fault_log=[])
    with pytest.raises(AssertionError, match="outside 1432.0..1568.0"):
        assert_pulses_in_window([bad], builtin_text("rig.toml"))
    off = SimpleNamespace(pulse_log=[SimpleNamespace(channel=5, pulse_us=0.0)], fault_log=[])
    assert assert_pulses_in_window([off], builtin_text("rig.toml")) == 1
    with pytest.raises(AssertionError, match="was changed"):
        check_files({"a": "1"}, {"a": "2"}, None, False, 0, False)
    with pytest.raises(AssertionError, match="unexpected new files"):
        check_files({}, {"b": "1"}, "out", False, 0, False)
    with pytest.raises(AssertionError, match="bad input"):
        check_files({}, {"out": "1"}, "out", False, 2, False)
    with pytest.raises(AssertionError, match="temp files"):
        check_files({}, {".out.x1.tmp": "1"}, "out", False, 1, False)
    check_files({"out": "1"}, {"out": "2"}, "out", True, 0, False)  # --force may replace


HAS_FAULT_HOOKS = hasattr(
    __import__("hsa_cli.sim.maestro_emulator", fromlist=["MaestroEmulator"]).MaestroEmulator,
    "set_fault_rates",
)
needs_hooks = pytest.mark.xfail(
    not HAS_FAULT_HOOKS,
    strict=True,
    reason="MaestroEmulator.set_fault_rates/inject/pulse_log (fault-injection hooks) not "
    "landed yet",
)

FAULT_KINDS = (
    "garbled_byte",
    "drop_byte",
    "bit_flip",
    "drop_reply",
    "timeout",
    "delay_reply",
    "vanish",
)


def rig_with(tmp: Path, crc: bool) -> str:
    text = builtin_text("rig.toml")
    if crc:
        text = text.replace("crc = false", "crc = true")
    (tmp / "rig.toml").write_text(text)
    return text


def maestro_cases() -> list[Any]:
    rng = random.Random(SEED + 3)
    cases = []
    for kind in FAULT_KINDS:
        for cmd in ("move", "play"):
            cases.append(pytest.param(kind, cmd, rng.randrange(2**32), id=f"{kind}-{cmd}"))
    for i in range(3):
        cases.append(
            pytest.param(
                "mixed", ("play", "move", "play")[i], rng.randrange(2**32), id=f"mixed-{i}"
            )
        )
    return cases


@needs_hooks
@pytest.mark.parametrize("kind,cmd,seed", maestro_cases())
def test_maestro_faults_keep_pulses_in_window(tmp_path, base, emulators, kind, cmd, seed):
    made, plan = emulators
    folder = fresh(tmp_path, base, "tiny.toml")
    # A garbled byte on a link without CRC can turn into another valid target: the CRC is
    # what makes the window hold under line noise (docs/reliability.md), so use it there.
    rig_text = rig_with(folder, crc=kind in ("garbled_byte", "mixed"))
    rng = random.Random(seed)
    if kind == "mixed":
        plan["rates"] = {k: 0.02 for k in FAULT_KINDS if k != "vanish"}
        plan["rates"]["garbled_byte"] = 0.002
        plan["seed"] = seed
        first = rng.choice([k for k in FAULT_KINDS if k != "vanish"])
        plan["queue"] = (
            [(first, 1, {"mask": 1 << rng.randrange(7)} if first == "garbled_byte" else {})]
            if cmd == "move"
            else []
        )
    else:
        kw = {"mask": 1 << rng.randrange(7)} if kind == "garbled_byte" else {}
        # a move makes a handful of exchanges: its fault comes at the first chance; a play
        # makes hundreds: its faults come at seeded random points of the run
        plan["queue"] = [(kind, 1, kw)] if cmd == "move" or kind == "garbled_byte" else []
        plan["rates"] = {} if plan["queue"] else {kind: 0.02 if kind == "vanish" else 0.05}
        plan["seed"] = seed
    if cmd == "move":
        args = ["move", "100", "80", "120", "60", "--port", "sim", "--config", "rig.toml", "--wait"]
        output = None
    else:
        args = [
            "play",
            "tiny.toml",
            "--rig",
            "sim",
            "--speed-rpm",
            "30",
            "--config",
            "rig.toml",
            "-o",
            "out.mcap",
        ]
        output = "out.mcap"
    res = run_cli(args, folder, allowed={0, 1}, output=output, stream=True)
    assert made, "no Maestro emulator was made"
    assert assert_pulses_in_window(made, rig_text) > 0 or res.exit_code == 1
    happened = sum(sum(e.fault_counts.values()) for e in made)
    assert happened >= 1, "no fault took effect: the case tests nothing"
    if kind == "vanish":
        assert res.exit_code == 1 and "error:" in res.output  # a vanished port is a rig fault
    if output and (folder / output).exists():
        run_cli(["info", output], folder, allowed={0})  # a failed run still leaves a
        # finished, readable recording


def test_requests_outside_the_window_send_nothing(tmp_path, base, emulators):
    made, _plan = emulators
    folder = fresh(tmp_path, base)
    rig_with(folder, crc=False)
    for angles in (
        ["200", "90", "90", "90"],
        ["90", "-5", "90", "90"],
        ["nan", "90", "90", "90"],
        ["90", "90", "inf", "90"],
    ):
        made.clear()
        run_cli(["move", *angles, "--port", "sim", "--config", "rig.toml"], folder, allowed={2})
        assert all(not e.rx_log for e in made), "bytes were sent for a refused move"


def test_speed_options_refuse_nan_and_negative(tmp_path, base):
    folder = fresh(tmp_path, base, "tiny.toml")
    for speed in ("nan", "-1", "inf"):
        run_cli(
            ["play", "tiny.toml", "--rig", "sim", "--speed-rpm", speed, "-o", "o.mcap"],
            folder,
            allowed={2},
            output="o.mcap",
        )
        run_cli(
            ["move", "90", "90", "90", "90", "--port", "sim", "--speed-rpm", speed],
            folder,
            allowed={2},
        )


# ---------------------------------------------------------------------------------------
# Subprocesses: real signals, kill -9, a full disk, and the pty Maestro of `hsa sim serve`

BOOTSTRAP = textwrap.dedent("""\
    import atexit, json, os, sys
    from hsa_cli.sim import maestro_emulator as me
    made = []
    original = me.MaestroEmulator.__init__
    def init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        made.append(self)
        rates = json.loads(os.environ.get("HSA_CAMPAIGN_RATES", "{}"))
        if rates and hasattr(self, "set_fault_rates"):
            self.set_fault_rates(rates, seed=int(os.environ["HSA_CAMPAIGN_SEED"]))
    me.MaestroEmulator.__init__ = init
    def dump():
        with open(os.environ["HSA_CAMPAIGN_PULSES"], "w") as fh:
            json.dump({"pulses": [[p.channel, p.pulse_us] for e in made
                                  for p in getattr(e, "pulse_log", [])],
                       "faults": sum(len(getattr(e, "fault_log", [])) for e in made)}, fh)
    atexit.register(dump)
    from hsa_cli.cli.app import main
    sys.argv = ["hsa", *sys.argv[1:]]
    main()
""")


class Child:
    """A child ``hsa`` process whose output a thread collects (so waiting for a line never
    blocks on a pipe buffer)."""

    def __init__(
        self, folder: Path, args: list[str], *, rates: dict | None = None, preexec: Any = None
    ) -> None:
        (folder / "bootstrap.py").write_text(BOOTSTRAP)
        env = dict(
            os.environ,
            HSA_CAMPAIGN_RATES=json.dumps(rates or {}),
            HSA_CAMPAIGN_SEED=str(SEED),
            HSA_CAMPAIGN_PULSES=str(folder / "pulses.json"),
            PYTHONUNBUFFERED="1",
            COLUMNS="100",
            OPENBLAS_NUM_THREADS="1",
        )
        self.p = subprocess.Popen(
            [sys.executable, str(folder / "bootstrap.py"), *args],
            cwd=folder,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            preexec_fn=preexec,
        )
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._collect, daemon=True)
        self._thread.start()

    def _collect(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line)

    def wait_for(self, needle: str, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = "".join(self.lines)
            if needle in text:
                return text
            if self.p.poll() is not None and not self._thread.is_alive():
                break
            time.sleep(0.02)
        raise AssertionError(f"never printed {needle!r}: {''.join(self.lines)[-1000:]}")

    def finish(self, timeout_s: float = 60.0) -> tuple[int, str]:
        code = self.p.wait(timeout=timeout_s)
        self._thread.join(timeout=10)
        return code, "".join(self.lines)


def in_window(pulses: list[list[float]], rig_text: str) -> None:
    windows = pulse_windows(rig_text)
    for ch, us in pulses:
        if us:
            lo, hi = windows[ch]
            assert lo <= us <= hi, f"pulse {us} us on channel {ch} outside {lo}..{hi}"


def test_signals_stop_a_sweep_cleanly(tmp_path):
    """SIGINT/SIGTERM/SIGHUP: exit 130/143/129, a finished readable recording, every pulse
    in the window (with Maestro faults on); SIGKILL: the file is recoverable. The four runs
    go in parallel."""
    rates = {"drop_reply": 0.002, "bit_flip": 0.002} if HAS_FAULT_HOOKS else {}
    runs = {}
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGKILL):
        folder = tmp_path / sig.name
        folder.mkdir()
        runs[sig] = (
            folder,
            Child(
                folder,
                ["sweep", "--rig", "sim", "-v", "--retries", "3", "-o", "sweep.mcap"],
                rates=rates,
            ),
        )
    waiting = dict(runs)
    deadline = time.monotonic() + 120
    while waiting and time.monotonic() < deadline:  # each gets its signal once it sweeps
        for sig, (_folder, child) in list(waiting.items()):
            if "state 2/" in "".join(child.lines):
                child.p.send_signal(sig)
                del waiting[sig]
            elif child.p.poll() is not None:
                raise AssertionError(f"sweep ended early: {''.join(child.lines)[-800:]}")
        time.sleep(0.02)
    assert not waiting, "a sweep never reached its second state"
    rig_text = builtin_text("rig.toml")
    for sig, (folder, child) in runs.items():
        code, out = child.finish()
        assert "Traceback" not in out, out
        assert code == (128 + sig if sig != signal.SIGKILL else -signal.SIGKILL), (code, out)
        if sig == signal.SIGKILL:
            res = run_cli(
                ["recover", "sweep.mcap", "-o", "rec.mcap"], folder, allowed={0}, output="rec.mcap"
            )
            assert "rec.mcap" in res.output
            run_cli(["info", "rec.mcap"], folder, allowed={0})
            continue
        assert f"stopped by {sig.name}" in out or sig == signal.SIGINT, out
        run_cli(["info", "sweep.mcap"], folder, allowed={0})
        log = json.loads((folder / "pulses.json").read_text())
        assert log["pulses"], "the sweep sent no target"
        in_window(log["pulses"], rig_text)


def _limit_file_size(limit: int) -> Any:
    def apply() -> None:
        import resource

        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_FSIZE as a full disk")
def test_a_full_disk_is_one_line_and_leaves_no_half_file(tmp_path, base):
    """RLIMIT_FSIZE makes writes past the limit fail with EFBIG, as a full disk does with
    ENOSPC (Python ignores SIGXFSZ): a one-shot output is whole or absent; a streaming
    recording ends with an error exit and stays readable up to its last flush."""
    fit_dir = tmp_path / "fit"
    fit_dir.mkdir()
    fresh(fit_dir, base, "sweep.mcap")
    log_dir = tmp_path / "log"
    log_dir.mkdir()
    fit = Child(fit_dir, ["fit", "sweep.mcap", "-o", "model.toml"], preexec=_limit_file_size(1000))
    log = Child(
        log_dir,
        ["log", "--rig", "sim", "--fast", "--duration", "30", "-o", "log.mcap"],
        preexec=_limit_file_size(40_000),
    )
    (code_fit, out_fit), (code_log, out_log) = fit.finish(120), log.finish(120)
    assert "Traceback" not in out_fit and "Traceback" not in out_log, out_fit + out_log
    assert code_fit == 2, out_fit
    assert "model.toml" in out_fit and "error:" in out_fit
    assert not (fit_dir / "model.toml").exists()
    assert not [n for n in os.listdir(fit_dir) if n.endswith(".tmp")]
    assert code_log == 1, out_log  # the rig run failed; what it recorded is kept
    assert "error: log.mcap: cannot write" in out_log, out_log
    assert (log_dir / "log.mcap").stat().st_size <= 40_000
    if (log_dir / "log.mcap").exists():
        run_cli(
            ["recover", "log.mcap", "-o", "rec.mcap"], log_dir, allowed={0, 2}, output="rec.mcap"
        )


@needs_hooks
def test_pty_maestro_of_sim_serve_under_faults(tmp_path):
    """`hsa sim serve` (real time, pty Maestro) with reply faults; a client `hsa move` over
    the pty either succeeds or fails with exit 1, and every pulse that reached the served
    emulator is in the window."""
    folder = tmp_path
    serve = Child(
        folder,
        ["sim", "serve", "--duration", "60"],
        rates={"bit_flip": 0.15, "drop_reply": 0.15, "timeout": 0.15},
    )
    try:
        seen = serve.wait_for("serving", timeout_s=60)
        port = next(
            line.split()[1] for line in seen.splitlines() if line.strip().startswith("--port ")
        )
        rig_text = rig_with(folder, crc=False)
        for angles in (["100", "80", "100", "80"], ["60", "120", "120", "60"]):
            run_cli(
                ["move", *angles, "--port", port, "--config", "rig.toml"], folder, allowed={0, 1}
            )
    finally:
        serve.p.send_signal(signal.SIGINT)
        code, out = serve.finish(30)
    assert "Traceback" not in out, out
    assert code == 0 and "stopped" in out, out  # Ctrl-C is how `hsa sim serve` ends
    log = json.loads((folder / "pulses.json").read_text())
    assert log["pulses"], "the served emulator received no target"
    assert log["faults"] > 0, "no fault took effect: the case tests nothing"
    in_window(log["pulses"], rig_text)
