"""The arrays the reader hands back: one rigid body's poses, servo samples, what a cut file
gave, one topic's listing. Plain frozen dataclasses of numpy arrays, nothing about files."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PoseArrays:
    """One rigid body's samples, oldest first. N samples.

    time_s (N,) host receive time, epoch s; motive_time_s (N,) Motive's clock, s (NaN when
    the file has no tracking topic); frame_number (N,) int64 (-1 when unknown);
    position_m (N, 3); quat_xyzw (N, 4); tracking_valid (N,) bool; mean_error_m (N,).
    """

    time_s: np.ndarray
    motive_time_s: np.ndarray
    frame_number: np.ndarray
    position_m: np.ndarray
    quat_xyzw: np.ndarray
    tracking_valid: np.ndarray
    mean_error_m: np.ndarray

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def select(self, mask: np.ndarray) -> PoseArrays:
        """The samples where ``mask`` (N,) bool or an index array selects."""
        return PoseArrays(*(getattr(self, f)[mask] for f in _POSE_FIELDS))

    @classmethod
    def empty(cls) -> PoseArrays:
        return cls(
            np.zeros(0),
            np.zeros(0),
            np.zeros(0, np.int64),
            np.zeros((0, 3)),
            np.zeros((0, 4)),
            np.zeros(0, bool),
            np.zeros(0),
        )


_POSE_FIELDS = (
    "time_s",
    "motive_time_s",
    "frame_number",
    "position_m",
    "quat_xyzw",
    "tracking_valid",
    "mean_error_m",
)


@dataclass(frozen=True)
class ServoArrays:
    """Servo samples, oldest first. M samples, order A, B, C, D.

    time_s (M,) epoch s; theta_deg (M, 4); pulse_us (M, 4); moving (M,) bool (always False
    for targets); speed_rpm (M,) commanded speed limit (NaN = unlimited / not a target).
    """

    time_s: np.ndarray
    theta_deg: np.ndarray
    pulse_us: np.ndarray
    moving: np.ndarray
    speed_rpm: np.ndarray

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @classmethod
    def empty(cls) -> ServoArrays:
        return cls(np.zeros(0), np.zeros((0, 4)), np.zeros((0, 4)), np.zeros(0, bool), np.zeros(0))


@dataclass(frozen=True)
class RecoveryInfo:
    """What the reader salvaged from a file that was not finished (crash, kill -9).

    bytes_total: file size; bytes_used: bytes up to the end of the last complete record;
    chunks: complete chunks recovered; chunks_skipped: corrupt chunks (CRC or
    decompression failure) skipped; messages: messages recovered; last_time_s: log time
    of the last recovered message (epoch s, NaN if none); reason: what ended the file.
    """

    bytes_total: int
    bytes_used: int
    chunks: int
    chunks_skipped: int
    messages: int
    last_time_s: float
    reason: str

    @property
    def bytes_lost(self) -> int:
        return self.bytes_total - self.bytes_used

    def describe(self) -> str:
        return (
            f"recovered {self.messages} messages in {self.chunks} chunks "
            f"({self.bytes_used} of {self.bytes_total} bytes; {self.bytes_lost} lost"
            + (f", {self.chunks_skipped} corrupt chunks skipped" if self.chunks_skipped else "")
            + f"): {self.reason}"
        )


@dataclass
class TopicInfo:
    topic: str
    schema_name: str
    message_encoding: str
    count: int
    time_s: np.ndarray  # (count,) log times, epoch s, sorted

    @property
    def foreign(self) -> bool:
        """Messages not in JSON (protobuf, ROS 2 CDR, ...): listed, never decoded."""
        return self.message_encoding != "json"


__all__ = ["PoseArrays", "RecoveryInfo", "ServoArrays", "TopicInfo"]
