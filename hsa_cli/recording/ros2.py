"""A recording as a rosbag2-profile MCAP (``hsa export ros2``): ROS 2 message types, CDR.

Written with mcap-ros2-support (the optional extra ``hsa[ros2]``, imported only when an
export runs: :func:`require_ros2_writer`): profile ``ros2``, schemas in ``ros2msg``
encoding (each with the full text of its dependencies, as rosbag2 writes them), messages
in ``cdr``. Topics:

* ``/mocap/<body>/pose`` — ``geometry_msgs/msg/PoseStamped`` per tracked sample of each
  rigid body (``<body>`` made a valid ROS 2 name: :func:`ros_topic_names`); header stamp =
  the sample time, ``frame_id`` ``world`` (Motive's world).
* ``/tf`` — ``tf2_msgs/msg/TFMessage`` per mocap frame: every body tracked in that frame,
  parent ``world``, child the body name.
* ``/tf_static`` — one ``TFMessage`` at the first exported time: parent ``world_zup``,
  child ``world``; a +90 deg rotation about x when the recording's world is Y-up (Motive's
  default), identity when it is Z-up (:func:`up_axis_for`). So a Z-up viewer (RViz,
  Foxglove) shows the platform upright in ``world_zup``.
* ``/servo/joint_states`` — ``sensor_msgs/msg/JointState`` per ``/servo/state`` sample:
  joints ``A B C D`` with the angle in radians; a servo without an angle (off) is left out
  of that message, a sample with none at all is left out.

Untracked samples (and any without a finite pose) are left out of the pose topics and
``/tf``. Log and publish times are the recording's log times, to the nanosecond. The file
is written whole or not at all (:func:`hsa_cli.files.atomic_write`). docs/ros2.md.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hsa_cli import __version__
from hsa_cli.errors import HsaError, InputError, RecordingError
from hsa_cli.recording.layouts import (
    SERVO_STATE_TOPIC,
    TF_STATIC_TOPIC,
    TF_TOPIC,
    UP_AXES,
    WORLD_FRAME,
    ZUP_FRAME,
    pose_topic,
    zup_rotation_xyzw,
)
from hsa_cli.recording.reader import Recording

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
JOINT_STATE = "sensor_msgs/msg/JointState"

JOINT_STATES_TOPIC = "/servo/joint_states"
JOINT_NAMES = ("A", "B", "C", "D")
EXTRA_HINT = "pip install 'hsa[ros2]'"

_SEP = "=" * 80

# The message definitions of rosbag2's ros2msg schemas: the type's own fields, then each
# type it uses after a separator line and "MSG: pkg/Type" (the .msg files of ROS 2 with
# their comments left out; field names, types and defaults as in the distributions).
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_POSE = "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
_TRANSFORM = "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n"
_TRANSFORM_STAMPED = (
    "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n"
)


def _msgdef(own: str, *deps: tuple[str, str]) -> str:
    return own + "".join(f"{_SEP}\nMSG: {name}\n{text}" for name, text in deps)


MSGDEFS: dict[str, str] = {
    POSE_STAMPED: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Pose", _POSE),
        ("geometry_msgs/Point", _POINT),
        ("geometry_msgs/Quaternion", _QUATERNION),
    ),
    TF_MESSAGE: _msgdef(
        "geometry_msgs/TransformStamped[] transforms\n",
        ("geometry_msgs/TransformStamped", _TRANSFORM_STAMPED),
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Transform", _TRANSFORM),
        ("geometry_msgs/Vector3", _POINT),
        ("geometry_msgs/Quaternion", _QUATERNION),
    ),
    JOINT_STATE: _msgdef(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n",
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
    ),
}

# builtin_interfaces/Time.sec is an int32: the last second it holds (2038-01-19T03:14:07Z)
_MAX_SEC = 2**31 - 1


class Ros2ExtraMissing(HsaError):
    """``hsa export ros2`` without mcap-ros2-support installed (exit 1)."""


def require_ros2_writer() -> Any:
    """mcap-ros2-support's Writer class, or a one-line error saying which extra to install."""
    try:
        from mcap_ros2.writer import Writer
    except ImportError:
        raise Ros2ExtraMissing(
            "export ros2 needs mcap-ros2-support, which is not installed (install the "
            f"optional extra: {EXTRA_HINT})"
        ) from None
    return Writer


def up_axis_for(rec: Recording, override: str | None) -> tuple[str, str]:
    """(up axis, where it came from): ``override`` (--up-axis) when given, else the
    recording's metadata ``up_axis``, else "y" (Motive's default)."""
    if override is not None:
        axis = override.strip().lower()
        if axis not in UP_AXES:
            raise InputError(f"--up-axis {override!r}: expected one of {', '.join(UP_AXES)}")
        return axis, "--up-axis"
    meta = rec.metadata.get("up_axis")
    if meta is None:
        return "y", "default (Motive streams Y-up)"
    axis = meta.strip().lower()
    if axis not in UP_AXES:
        raise RecordingError(
            f"{rec.path}: metadata up_axis = {meta!r}, expected one of {', '.join(UP_AXES)} "
            "(give --up-axis y|z)"
        )
    return axis, "recording metadata"


_NOT_NAME = re.compile(r"[^A-Za-z0-9_]+")


def ros_topic_names(bodies: list[str]) -> dict[str, str]:
    """The pose topic of each body: ``/mocap/<body>/pose`` with ``<body>`` made a valid ROS
    2 name token (Motive allows names such as "Rigid Body 1"; ROS 2 topic tokens hold only
    letters, digits and single underscores and do not start with a digit): other
    characters become "_", repeats collapse, a leading digit gets "body_" before it; two
    bodies that would share a token get "_2", "_3"... in name order. Frame ids in /tf keep
    the body's own name (as the recording's own /tf has it)."""
    out: dict[str, str] = {}
    taken: set[str] = set()
    for body in sorted(bodies):
        token = re.sub(r"_+", "_", _NOT_NAME.sub("_", body)).strip("_") or "body"
        if token[0].isdigit():
            token = f"body_{token}"
        base, k = token, 2
        while token in taken:
            token, k = f"{base}_{k}", k + 1
        taken.add(token)
        out[body] = f"/mocap/{token}/pose"
    return out


def _log_ns(rec: Recording, topic: str, time_s: np.ndarray) -> np.ndarray:
    """Exact log times (N,) int64 ns of ``topic``'s messages, in the order of the reader's
    arrays for it (``time_s`` (N,) epoch s): the float seconds lose up to ~0.2 us."""
    t_ns, _bodies = rec.raw_messages(topic)
    del _bodies
    if t_ns.shape == time_s.shape and (
        t_ns.size == 0 or float(np.max(np.abs(t_ns * 1e-9 - time_s))) < 1e-6
    ):
        return t_ns.astype(np.int64)
    # a safeguard only: the reader gives a topic's raw messages and its arrays in one order
    return np.round(time_s * 1e9).astype(np.int64)


def _stamps(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sec (N,), nanosec (N,)) int64 of builtin_interfaces/Time for log times ``t_ns`` ns."""
    sec, nsec = np.divmod(t_ns.astype(np.int64), 1_000_000_000)
    return sec, nsec


@dataclass
class _BodySamples:
    """The tracked samples of one body: t_ns (K,) int64 log times; pose7 (K, 7) float64
    [x, y, z (m), qx, qy, qz, qw] as recorded."""

    name: str
    topic: str  # its ROS 2 pose topic (ros_topic_names)
    t_ns: np.ndarray
    pose7: np.ndarray
    left_out: int  # untracked samples (or without a finite pose)


@dataclass
class Ros2Report:
    """What :func:`export_ros2` wrote. Counts are messages."""

    output: Path
    up_axis: str
    up_axis_source: str
    poses: dict[str, int] = field(default_factory=dict)  # body -> PoseStamped written
    pose_topics: dict[str, str] = field(default_factory=dict)  # body -> its ROS 2 topic
    untracked: dict[str, int] = field(default_factory=dict)  # body -> samples left out
    tf: int = 0  # TFMessages on /tf
    joint_states: int = 0
    servo_left_out: int = 0  # /servo/state samples with no servo angle at all
    servo_off_joints: int = 0  # joints left out of a message (servo without an angle)
    messages: int = 0  # every message written, /tf_static included
    first_ns: int = 0
    last_ns: int = 0
    topics: dict[str, str] = field(default_factory=dict)  # topic -> ROS 2 type

    @property
    def rotation_text(self) -> str:
        return "+90 deg about x (Y-up world)" if self.up_axis == "y" else "identity (Z-up world)"


def _body_samples(rec: Recording, body: str, topic: str) -> _BodySamples:
    p = rec.pose(body)
    t_ns = _log_ns(rec, pose_topic(body), p.time_s)
    keep = (
        p.tracking_valid
        & np.isfinite(p.position_m).all(axis=1)
        & np.isfinite(p.quat_xyzw).all(axis=1)
    )
    pose7 = np.concatenate([p.position_m[keep], p.quat_xyzw[keep]], axis=1)
    return _BodySamples(body, topic, t_ns[keep], pose7, int(keep.size - np.count_nonzero(keep)))


class _Stream(ABC):
    """One topic's messages in the making: log times ``t_ns`` (K,) int64 and ``message(i)``
    building the i-th message's dict from numpy arrays only when it is written (an hour of
    mocap as dicts, or even as Python lists of floats, would take gigabytes)."""

    topic: str
    ros_type: str
    t_ns: np.ndarray

    @abstractmethod
    def message(self, i: int) -> dict[str, Any]:
        """The i-th message (0 <= i < K) as the dict mcap-ros2-support encodes."""


def _stamp(sec: int, nsec: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id}


def _transform(sec: int, nsec: int, parent: str, child: str, v: list[float]) -> dict[str, Any]:
    """geometry_msgs/TransformStamped; ``v`` = [x, y, z (m), qx, qy, qz, qw]."""
    return {
        "header": _stamp(sec, nsec, parent),
        "child_frame_id": child,
        "transform": {
            "translation": {"x": v[0], "y": v[1], "z": v[2]},
            "rotation": {"x": v[3], "y": v[4], "z": v[5], "w": v[6]},
        },
    }


class _PoseStream(_Stream):
    """geometry_msgs/msg/PoseStamped of one body's tracked samples, frame ``world``."""

    ros_type = POSE_STAMPED

    def __init__(self, b: _BodySamples) -> None:
        self.topic = b.topic
        self.t_ns = b.t_ns
        self._sec, self._nsec = _stamps(b.t_ns)
        self._pose = b.pose7

    def message(self, i: int) -> dict[str, Any]:
        x, y, z, qx, qy, qz, qw = self._pose[i].tolist()
        return {
            "header": _stamp(int(self._sec[i]), int(self._nsec[i]), WORLD_FRAME),
            "pose": {
                "position": {"x": x, "y": y, "z": z},
                "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
            },
        }


class _TfStream(_Stream):
    """tf2_msgs/msg/TFMessage per distinct sample time over all bodies (a mocap frame),
    holding every body tracked at that time (bodies in name order), parent ``world``."""

    topic = TF_TOPIC
    ros_type = TF_MESSAGE

    def __init__(self, bodies: list[_BodySamples]) -> None:
        none = [np.zeros(0, np.int64)]
        t_all = np.concatenate([b.t_ns for b in bodies] or none)
        which = np.concatenate([np.full(b.t_ns.size, k) for k, b in enumerate(bodies)] or none)
        row = np.concatenate([np.arange(b.t_ns.size) for b in bodies] or none)
        order = np.lexsort((which, t_all))  # by time, then body
        t_all = t_all[order].astype(np.int64)
        self._which = which[order].astype(np.int64)  # (T,) body of each transform
        self._row = row[order].astype(np.int64)  # (T,) its sample within the body
        self.t_ns, start = np.unique(t_all, return_index=True)
        self._bounds = np.append(start, t_all.size)  # frame i: transforms bounds[i:i+2]
        self._sec, self._nsec = _stamps(self.t_ns)
        self._names = [b.name for b in bodies]
        self._pose = [b.pose7 for b in bodies]

    def message(self, i: int) -> dict[str, Any]:
        sec, nsec = int(self._sec[i]), int(self._nsec[i])
        a, b = int(self._bounds[i]), int(self._bounds[i + 1])
        return {
            "transforms": [
                _transform(sec, nsec, WORLD_FRAME, self._names[w], self._pose[w][r].tolist())
                for w, r in zip(self._which[a:b].tolist(), self._row[a:b].tolist(), strict=True)
            ]
        }


class _JointStream(_Stream):
    """sensor_msgs/msg/JointState per /servo/state sample with at least one angle: joints
    A B C D in rad; a joint without an angle (servo off) is left out of its message."""

    topic = JOINT_STATES_TOPIC
    ros_type = JOINT_STATE

    def __init__(self, rec: Recording) -> None:
        s = rec.servo_state
        t_ns = _log_ns(rec, SERVO_STATE_TOPIC, s.time_s) if len(s) else np.zeros(0, np.int64)
        theta_rad = np.deg2rad(s.theta_deg)  # (M, 4)
        have = np.isfinite(theta_rad)
        keep = have.any(axis=1)
        self.t_ns = t_ns[keep]
        self.left_out = int(keep.size - np.count_nonzero(keep))  # samples without any angle
        self.joints_off = int(np.count_nonzero(~have[keep]))  # joints left out of messages
        self._sec, self._nsec = _stamps(self.t_ns)
        self._rad = theta_rad[keep]  # (M', 4) rad
        self._have = have[keep]  # (M', 4) bool

    def message(self, i: int) -> dict[str, Any]:
        ok = self._have[i].tolist()
        return {
            "header": _stamp(int(self._sec[i]), int(self._nsec[i]), ""),
            "name": [n for n, o in zip(JOINT_NAMES, ok, strict=True) if o],
            "position": [v for v, o in zip(self._rad[i].tolist(), ok, strict=True) if o],
            "velocity": [],
            "effort": [],
        }


def export_ros2(
    rec: Recording,
    out: str | Path,
    *,
    up_axis: str | None = None,
    force: bool = False,
    label: str | None = None,
) -> Ros2Report:
    """Write recording ``rec`` to ``out`` as a rosbag2-profile MCAP (module docstring).

    ``up_axis`` ("y" | "z" | None: the recording's metadata, else "y") chooses the static
    transform. Messages are written in log-time order (at one time: poses by body, /tf,
    joint states). Raises Ros2ExtraMissing without mcap-ros2-support, RecordingError when
    there is nothing to export or a time does not fit ROS 2's int32 seconds, InputError
    for the output (files.py's rules: no replacing without ``force``, whole or nothing).
    """
    from hsa_cli.files import atomic_write

    writer_cls = require_ros2_writer()
    axis, axis_from = up_axis_for(rec, up_axis)
    out = Path(out)
    rep = Ros2Report(out, axis, axis_from)

    names = ros_topic_names(rec.bodies())
    bodies = [_body_samples(rec, name, names[name]) for name in rec.bodies()]
    joints = _JointStream(rec)
    streams: list[_Stream] = [*(_PoseStream(b) for b in bodies), _TfStream(bodies), joints]
    t_all = np.concatenate([st.t_ns for st in streams]).astype(np.int64)
    if t_all.size == 0:
        raise RecordingError(
            f"{rec.path}: nothing to export (no tracked pose samples and no servo angles)"
        )
    first_ns, last_ns = int(t_all.min()), int(t_all.max())
    if last_ns // 1_000_000_000 > _MAX_SEC:
        raise RecordingError(
            f"{rec.path}: times after 2038-01-19 do not fit ROS 2's builtin_interfaces/Time "
            "(int32 seconds)"
        )
    which = np.concatenate([np.full(st.t_ns.size, k) for k, st in enumerate(streams)])
    index = np.concatenate([np.arange(st.t_ns.size) for st in streams])
    order = np.lexsort((which, t_all))  # by time, then stream

    sec, nsec = divmod(first_ns, 1_000_000_000)
    rotation = list(zup_rotation_xyzw(axis))
    static = {"transforms": [_transform(sec, nsec, ZUP_FRAME, WORLD_FRAME, [0.0] * 3 + rotation)]}
    with atomic_write(out, force=force, label=label, binary=True) as fh:
        writer = writer_cls(fh)
        schemas = {name: writer.register_msgdef(name, text) for name, text in MSGDEFS.items()}
        writer.add_metadata("hsa_export", _export_metadata(rec, axis, axis_from))
        if rec.metadata:
            writer.add_metadata("hsa_source", dict(rec.metadata))
        rig = rec.attachments.get("rig.toml")
        if rig is not None:  # the rig the recording was made with, as it carries it
            writer.add_attachment(0, first_ns, "rig.toml", "application/toml", rig)
        writer.write_message(
            TF_STATIC_TOPIC, schemas[TF_MESSAGE], static, log_time=first_ns, publish_time=first_ns
        )
        seq = [0] * len(streams)
        for k, i, t in zip(
            which[order].tolist(), index[order].tolist(), t_all[order].tolist(), strict=True
        ):
            st = streams[k]
            writer.write_message(
                st.topic,
                schemas[st.ros_type],
                st.message(i),
                log_time=t,
                publish_time=t,
                sequence=seq[k],
            )
            seq[k] += 1
        writer.finish()

    rep.topics[TF_STATIC_TOPIC] = TF_MESSAGE
    for st in streams:
        if st.t_ns.size:
            rep.topics[st.topic] = st.ros_type
    for b in bodies:
        rep.poses[b.name] = int(b.t_ns.size)
        rep.pose_topics[b.name] = b.topic
        rep.untracked[b.name] = b.left_out
    rep.tf = int(streams[-2].t_ns.size)
    rep.joint_states = int(joints.t_ns.size)
    rep.servo_left_out = joints.left_out
    rep.servo_off_joints = joints.joints_off
    rep.messages = 1 + int(t_all.size)
    rep.first_ns, rep.last_ns = first_ns, last_ns
    return rep


def _export_metadata(rec: Recording, axis: str, axis_from: str) -> dict[str, str]:
    """The ``hsa_export`` metadata record: what made the file, from what, which up axis."""
    return {
        "tool": "hsa",
        "tool_version": __version__,
        "command": "hsa export ros2",
        "source": Path(rec.path).name,
        "source_recording_format": rec.metadata.get("recording_format", ""),
        "up_axis": axis,
        "up_axis_from": axis_from,
        "static_transform": f"{ZUP_FRAME} -> {WORLD_FRAME}",
    }


__all__ = [
    "JOINT_NAMES",
    "JOINT_STATE",
    "JOINT_STATES_TOPIC",
    "MSGDEFS",
    "POSE_STAMPED",
    "TF_MESSAGE",
    "TF_STATIC_TOPIC",
    "TF_TOPIC",
    "UP_AXES",
    "ZUP_FRAME",
    "Ros2ExtraMissing",
    "Ros2Report",
    "export_ros2",
    "require_ros2_writer",
    "ros_topic_names",
    "up_axis_for",
    "zup_rotation_xyzw",
]
