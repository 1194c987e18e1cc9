"""Compatibility module: the recording layer as it was importable before it was split.

The code lives in ``writer`` (RecordingWriter, rewrite_recording), ``mcap_file`` (the MCAP
file writer and its disk-full-safe sink), ``reader`` (read_recording, Recording),
``decode`` (bulk decoding), ``layouts`` (the table of message layouts, topics, schemas) and
``arrays`` (PoseArrays, ServoArrays, ...); see docs/recording-format.md. New code imports
from ``hsa_cli.recording`` (or those modules).

``_os_write`` (the ``os.write`` the sink writes with) is forwarded: a test that replaces
``mcap_io._os_write`` replaces the sink's.
"""

from __future__ import annotations

import sys
import types
from typing import Any

from hsa_cli.recording import mcap_file as _mcap_file
from hsa_cli.recording.arrays import PoseArrays, RecoveryInfo, ServoArrays, TopicInfo
from hsa_cli.recording.layouts import (
    JSON_ENCODING,
    META_NAME,
    RECORDING_FORMAT,
    SCHEMA_NAMES,
    SERVO_STATE_TOPIC,
    SERVO_TARGETS_TOPIC,
    SWEEP_STATE_TOPIC,
    TF_TOPIC,
    WORLD_FRAME,
    pose_topic,
    schema,
    schema_check,
    schema_text,
    tracking_topic,
)
from hsa_cli.recording.mcap_file import MAGIC
from hsa_cli.recording.reader import Recording, read_recording, read_recordings
from hsa_cli.recording.writer import RecordingWriter, rewrite_recording

_os_write = _mcap_file._os_write


class _Forwarding(types.ModuleType):
    def __setattr__(self, name: str, value: Any) -> None:
        if name == "_os_write":
            _mcap_file._os_write = value
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Forwarding

__all__ = ["JSON_ENCODING", "MAGIC", "META_NAME", "RECORDING_FORMAT", "SCHEMA_NAMES",
           "SERVO_STATE_TOPIC", "SERVO_TARGETS_TOPIC", "SWEEP_STATE_TOPIC", "TF_TOPIC",
           "WORLD_FRAME", "PoseArrays", "Recording", "RecordingWriter", "RecoveryInfo",
           "ServoArrays", "TopicInfo", "pose_topic", "read_recording", "read_recordings",
           "rewrite_recording", "schema", "schema_check", "schema_text", "tracking_topic"]
