"""The one output policy (hsa_cli/files.py): refuse, folder rule, whole-or-nothing, umask."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from hsa_cli.errors import InputError
from hsa_cli.files import (
    atomic_write,
    check_new_output,
    discard_stream,
    ensure_output_dir,
    open_new_stream,
    umask_mode,
    write_text,
)


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def test_refuses_existing_without_force(tmp_path: Path) -> None:
    out = tmp_path / "model.toml"
    out.write_text("old")
    with pytest.raises(InputError, match="exists .use --force"):
        write_text(out, "new", force=False, label="--out model.toml")
    assert out.read_text() == "old"
    write_text(out, "new", force=True)
    assert out.read_text() == "new"


def test_missing_folder_is_named(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"folder .*nope does not exist"):
        check_new_output(tmp_path / "nope" / "x.csv", force=False)
    with pytest.raises(InputError, match="is a folder"):
        check_new_output(tmp_path, force=True)


def test_umask_permissions(tmp_path: Path, umask_022) -> None:
    out = tmp_path / "rig.toml"
    write_text(out, "x = 1\n")
    assert stat.S_IMODE(out.stat().st_mode) == 0o644 == umask_mode()
    with open_new_stream(tmp_path / "r.mcap", force=False) as fh:
        fh.write(b"x")
    assert stat.S_IMODE((tmp_path / "r.mcap").stat().st_mode) == 0o644


def test_failure_leaves_target_and_no_temp(tmp_path: Path) -> None:
    out = tmp_path / "a.csv"
    out.write_text("keep")
    with pytest.raises(RuntimeError), atomic_write(out, force=True) as fh:
        fh.write("half")
        raise RuntimeError("boom")
    assert out.read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv"]


def test_planted_symlink_tmp_is_not_followed(tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "out.csv.tmp").symlink_to(victim)
    write_text(tmp_path / "out.csv", "data", force=False)
    assert victim.read_text() == "precious"
    assert (tmp_path / "out.csv").read_text() == "data"


def test_stream_refuses_existing_and_discard_removes(tmp_path: Path) -> None:
    out = tmp_path / "log.mcap"
    fh = open_new_stream(out, force=False)
    discard_stream(fh, out)
    assert not out.exists()
    out.write_bytes(b"old")
    with pytest.raises(InputError, match="exists"):
        open_new_stream(out, force=False)
    assert out.read_bytes() == b"old"


def test_ensure_output_dir(tmp_path: Path) -> None:
    d = ensure_output_dir(tmp_path / "runs")
    assert d.is_dir()
    with pytest.raises(InputError, match="does not exist"):
        ensure_output_dir(tmp_path / "a" / "b")
    (tmp_path / "f").write_text("")
    with pytest.raises(InputError, match="not a folder"):
        ensure_output_dir(tmp_path / "f")
