"""The one rule for which rig applies to a recording (fit, evaluate, export)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from hsa_cli.errors import FitError, RecordingError
from hsa_cli.model import builtin_text
from hsa_cli.rig_choice import rig_for_recording, rig_for_sweep, sha256_file

TOP = builtin_text("rig.toml").replace('platform_body = "platform"', 'platform_body = "top"')


def rec(text: str | None, name: str = "r.mcap") -> SimpleNamespace:
    return SimpleNamespace(rig_toml=text, path=Path(name))


def test_recording_rig_order(tmp_path):
    cfg = tmp_path / "builtin.toml"
    cfg.write_text(builtin_text("rig.toml"))
    assert rig_for_recording(rec(TOP), None).platform_body == "top"
    assert rig_for_recording(rec(TOP), cfg).platform_body == "platform"  # --config wins
    assert rig_for_recording(rec(None), None).platform_body == "platform"
    assert rig_for_recording(None, None).platform_body == "platform"
    # an attachment that does not parse counts as none (evaluate, export)
    assert rig_for_recording(rec("[geometry\n"), None).platform_body == "platform"
    deep = "x = " + "[" * 10_000 + "]" * 10_000
    assert rig_for_recording(rec(deep), None).platform_body == "platform"


def test_sweep_rig_is_strict_and_must_agree(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    choice = rig_for_sweep([(a, rec(TOP)), (b, rec(TOP))], None)
    assert choice.rig.platform_body == "top" and choice.origin.endswith("(attached rig.toml)")
    with pytest.raises(FitError, match="mixed rigs.*mocap.platform_body"):
        rig_for_sweep([(a, rec(TOP)), (b, rec(None))], None)
    with pytest.raises(RecordingError, match=r"a.mcap \(attached rig.toml\): .*nested deeper"):
        rig_for_sweep([(a, rec("x = " + "[" * 10_000 + "]" * 10_000))], None)
    cfg = tmp_path / "builtin.toml"
    cfg.write_text(builtin_text("rig.toml"))
    over = rig_for_sweep([(a, rec(TOP))], cfg)
    assert over.rig.platform_body == "platform" and "overriding" in over.origin
    none = rig_for_sweep([(a, rec(None))], cfg)
    assert none.origin.endswith(f"(--config; {a} has no attached rig.toml)")


def test_sha256_file(tmp_path):
    p = tmp_path / "x"
    p.write_bytes(b"abc")
    assert sha256_file(p) == ("ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad")
