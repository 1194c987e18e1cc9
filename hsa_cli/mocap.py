"""What every motion-capture source hands out, whatever its back-end.

The NatNet client (``hsa_cli.hardware.natnet``) and the simulated rig's in-process source
both produce ``MocapFrame`` objects; recorders, the sweep and ``hsa log`` consume them.
Positions are in metres and quaternions (x, y, z, w) in the mocap world frame, as Motive
streams them.

``BodySurvey`` tallies a stream body by body for ``hsa mocap bodies`` (the asset list: which
rigid bodies there are, whether they are tracked, how well, where).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True, slots=True)
class BodyPose:
    """One rigid body in one frame (mocap world frame, SI units)."""

    name: str
    body_id: int
    position_m: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]
    tracking_valid: bool = True
    mean_error_m: float = 0.0


@dataclass(slots=True)
class MocapFrame:
    """One motion-capture frame.

    ``motive_time_s`` is the server's own timestamp (Motive's, seconds since it started);
    ``host_time_s`` is when this host received the frame, on the recorder's clock (epoch s).
    """

    frame_number: int
    motive_time_s: float
    host_time_s: float
    bodies: dict[str, BodyPose] = field(default_factory=dict)


@dataclass(slots=True)
class MocapStats:
    """Counters a source keeps so status views can show what was lost and why."""

    frames: int = 0
    dropped_frames: int = 0  # gaps in frame numbers (and frames nobody polled in time)
    malformed_packets: int = 0
    foreign_packets: int = 0  # not NatNet, or not from the server the client talks to
    untracked_samples: int = 0  # body samples with tracking_valid False
    kernel_drops: int = 0  # datagrams the OS dropped (full receive buffer), where it tells


@dataclass(frozen=True, slots=True)
class BodyDescription:
    """A rigid body as the source describes it before any frame (NatNet's MODELDEF): name,
    Motive id (None when the source gives none), parent id (-1: none), marker count (None:
    not described)."""

    name: str
    body_id: int | None = None
    parent_id: int = -1
    markers: int | None = None


@dataclass(slots=True)
class _Tally:
    body_id: int | None
    described: bool = False
    markers: int | None = None
    seen: int = 0  # frames the body was in
    tracked: int = 0  # of those, tracking valid
    err_sum_m: float = 0.0  # over tracked samples
    last_position_m: tuple[float, float, float] | None = None  # last tracked
    last_frame: int = -1  # index of the last frame it was tracked in
    first_order: int = 0


@dataclass
class BodyStatus:
    """One rigid body's line in the listing (``hsa mocap bodies``), over ``frames`` frames.

    state: "tracked" (tracked in the latest frame), "lost" (tracked earlier, not in the
    latest frame), "untracked" (streamed but never tracked), "not streamed" (described but in
    no frame). fraction_tracked: tracked samples / frames received. mean_error_mm: Motive's
    mean marker error over the tracked samples. position_mm: the last tracked position
    (mocap world frame). role: "base"/"platform" for the rig's bodies.
    """

    name: str
    body_id: int | None
    state: str
    fraction_tracked: float
    tracked: int
    seen: int
    mean_error_mm: float | None
    position_mm: tuple[float, float, float] | None
    described: bool
    markers: int | None
    role: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "id": self.body_id,
            "role": self.role,
            "state": self.state,
            "fraction_tracked": self.fraction_tracked,
            "tracked_samples": self.tracked,
            "frames_present": self.seen,
            "mean_error_mm": self.mean_error_mm,
            "position_mm": None if self.position_mm is None else list(self.position_mm),
            "described": self.described,
            "markers": self.markers,
        }


class BodySurvey:
    """Tallies frames body by body (memory: one record per body, whatever the duration),
    against the bodies the source describes; :meth:`statuses` gives the listing.

    ``described``: the source's model list (MODELDEF), in its order; bodies seen only in
    frames are added after them in the order they first appear."""

    def __init__(self, described: Iterable[BodyDescription] = ()) -> None:
        self.frames = 0
        self.first_host_time_s = math.nan  # receipt times of the first and last frame
        self.last_host_time_s = math.nan
        # The stream on the server's clock: frame-number steps and Motive-time steps summed
        # over consecutive frames where both go forward (a restart's jump back is skipped).
        self._last_stamp: tuple[int, float] | None = None
        self._stream_frames = 0
        self._stream_span_s = 0.0
        self._bodies: dict[str, _Tally] = {}
        for d in described:
            self._bodies[d.name] = _Tally(d.body_id, True, d.markers, first_order=len(self._bodies))

    def describe(self, d: BodyDescription) -> None:
        """A body the source describes (a MODELDEF that arrived or changed while watching)."""
        t = self._bodies.get(d.name)
        if t is None:
            self._bodies[d.name] = _Tally(d.body_id, True, d.markers, first_order=len(self._bodies))
            return
        t.described = True
        t.markers = d.markers if d.markers is not None else t.markers
        if d.body_id is not None:
            t.body_id = d.body_id

    def add(self, frame: MocapFrame) -> None:
        """One frame: every body in it counted; a tracked sample's error and position kept."""
        k = self.frames
        self.frames += 1
        if k == 0:
            self.first_host_time_s = float(frame.host_time_s)
        self.last_host_time_s = float(frame.host_time_s)
        stamp = (int(frame.frame_number), float(frame.motive_time_s))
        if self._last_stamp is not None:
            d_frames = stamp[0] - self._last_stamp[0]
            d_s = stamp[1] - self._last_stamp[1]
            if d_frames > 0 and 0.0 < d_s < math.inf:
                self._stream_frames += d_frames
                self._stream_span_s += d_s
        self._last_stamp = stamp
        for name, body in frame.bodies.items():
            t = self._bodies.get(name)
            if t is None:
                t = self._bodies[name] = _Tally(body.body_id, first_order=len(self._bodies))
            elif t.body_id is None:
                t.body_id = body.body_id
            t.seen += 1
            pos = body.position_m
            ok = bool(body.tracking_valid) and all(math.isfinite(float(v)) for v in pos)
            if ok:
                t.tracked += 1
                err = float(body.mean_error_m)
                t.err_sum_m += err if math.isfinite(err) and err >= 0 else 0.0
                t.last_position_m = (float(pos[0]), float(pos[1]), float(pos[2]))
                t.last_frame = k

    @property
    def rate_hz(self) -> float | None:
        """The stream's frame rate (Hz) on the server's clock: frame-number steps over
        Motive-timestamp steps, summed over consecutive frames (None for fewer than two).

        Receipt times are not used while the server's timestamps go forward: frames that
        arrive in a burst (a receiver scheduled late, a server catching up, frames queued
        during the handshake) shorten the span of receipt times and raised the rate
        (121.9 Hz for a 120 Hz stream). Lost frames do not lower it (the source's stats
        count them). A source without timestamps of its own (all equal): the frames'
        n - 1 intervals over the span of their receipt times.
        """
        if self.frames < 2:
            return None
        if self._stream_span_s > 0:
            return self._stream_frames / self._stream_span_s
        span = self.last_host_time_s - self.first_host_time_s
        return (self.frames - 1) / span if span > 0 else None

    def extend(self, frames: Iterable[MocapFrame]) -> None:
        for f in frames:
            self.add(f)

    def statuses(self, roles: dict[str, str] | None = None) -> list[BodyStatus]:
        """The listing, described bodies first (MODELDEF order), then the others by first
        appearance; ``roles``: body name -> role ("base", "platform")."""
        roles = roles or {}
        out = []
        for name, t in sorted(self._bodies.items(), key=lambda kv: kv[1].first_order):
            if t.seen == 0:
                state = "not streamed"
            elif t.tracked == 0:
                state = "untracked"
            elif t.last_frame == self.frames - 1:
                state = "tracked"
            else:
                state = "lost"
            out.append(
                BodyStatus(
                    name,
                    t.body_id,
                    state,
                    t.tracked / self.frames if self.frames else 0.0,
                    t.tracked,
                    t.seen,
                    t.err_sum_m / t.tracked * 1000.0 if t.tracked else None,
                    None
                    if t.last_position_m is None
                    else (
                        t.last_position_m[0] * 1000.0,
                        t.last_position_m[1] * 1000.0,
                        t.last_position_m[2] * 1000.0,
                    ),
                    t.described,
                    t.markers,
                    roles.get(name),
                )
            )
        return out

    def missing(self, names: Sequence[str]) -> list[str]:
        """Of ``names`` (the rig's bodies), those neither described nor streamed."""
        return [n for n in names if n not in self._bodies]


# The MocapSource protocol lives with the run loop's other interfaces (hsa_cli.protocols);
# re-exported here, where sources and consumers have always found it.
from hsa_cli.protocols import MocapSource  # noqa: E402

__all__ = [
    "BodyDescription",
    "BodyPose",
    "BodyStatus",
    "BodySurvey",
    "MocapFrame",
    "MocapSource",
    "MocapStats",
]
