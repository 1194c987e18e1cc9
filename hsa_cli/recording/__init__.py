"""Recordings: MCAP writer/reader (numpy arrays out), sweep-state summaries, CSV table.

The public API is the contract in docs/architecture.md ("Recording API"); the file layout
is docs/recording-format.md.
"""

from hsa_cli.recording.errors import RecordingWriteError
from hsa_cli.recording.mcap_io import (
    RECORDING_FORMAT,
    PoseArrays,
    Recording,
    RecordingWriter,
    RecoveryInfo,
    ServoArrays,
    pose_topic,
    read_recording,
    read_recordings,
    rewrite_recording,
    tracking_topic,
)
from hsa_cli.recording.summary import sweep_state_arrays, sweep_state_summary

__all__ = [
    "RECORDING_FORMAT",
    "PoseArrays",
    "Recording",
    "RecordingWriteError",
    "RecordingWriter",
    "RecoveryInfo",
    "ServoArrays",
    "pose_topic",
    "read_recording",
    "read_recordings",
    "rewrite_recording",
    "sweep_state_arrays",
    "sweep_state_summary",
    "tracking_topic",
]
