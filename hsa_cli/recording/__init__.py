"""Recordings: MCAP writer/reader (numpy arrays out), sweep-state summaries, CSV table.

Modules: ``layouts`` (the table of message layouts), ``writer`` + ``mcap_file`` (writing),
``reader`` + ``decode`` (streaming reader, bulk decoding), ``arrays`` (the array types).

The public API is the contract in docs/architecture.md ("Recording API"); the file layout
is docs/recording-format.md.
"""

from hsa_cli.recording.arrays import PoseArrays, RecoveryInfo, ServoArrays
from hsa_cli.recording.errors import RecordingWriteError
from hsa_cli.recording.layouts import RECORDING_FORMAT, pose_topic, tracking_topic
from hsa_cli.recording.reader import Recording, read_recording, read_recordings
from hsa_cli.recording.summary import sweep_state_arrays, sweep_state_summary
from hsa_cli.recording.writer import RecordingWriter, rewrite_recording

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
