"""The sweep core's layering (issue 16): hsa_cli.sweep and the run loop it is built on
(hsa_cli.recorder, hsa_cli.protocols) import no recording layer and no mcap; the writer is
an injected sink, summaries an injected StateSummarizer, resume data plain SweepPieces
(hsa_cli.sweep_pieces, the merge rule hsa fit and hsa merge share)."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import resources

from hsa_cli.recording.summary import STATUSES as RECORDING_STATUSES
from hsa_cli.sweep import SETTLE_OUTCOMES, STATUSES


def _modules_after_import(module: str) -> list[str]:
    code = (
        f"import sys, json, {module}; "
        "print(json.dumps(sorted(m for m in sys.modules if m == 'mcap' or "
        "m.startswith(('mcap.', 'hsa_cli.recording', 'hsa_cli.sim', 'hsa_cli.cli')))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_run_loop_cores_import_no_recording_layer_no_mcap_no_cli_no_simulator():
    for module in (
        "hsa_cli.sweep",
        "hsa_cli.recorder",
        "hsa_cli.protocols",
        "hsa_cli.play",
        "hsa_cli.run_stop",
        "hsa_cli.sweep_pieces",
        "hsa_cli.sweep_run",
        "hsa_cli.servo_stop",
    ):
        assert _modules_after_import(module) == [], module


def test_sweep_statuses_are_the_recording_layers():
    assert STATUSES == RECORDING_STATUSES


def test_settle_outcomes_are_the_schemas():
    schema = json.loads(
        resources.files("hsa_cli.recording")
        .joinpath("schemas/hsa.SweepState.json")
        .read_text(encoding="utf-8")
    )
    assert tuple(schema["properties"]["settle_method"]["enum"]) == SETTLE_OUTCOMES
    assert tuple(schema["properties"]["status"]["enum"]) == STATUSES
