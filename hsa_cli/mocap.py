"""What every motion-capture source hands out, whatever its back-end.

The NatNet client (``hsa_cli.hardware.natnet``) and the simulated rig's in-process source
both produce ``MocapFrame`` objects; recorders, the sweep and ``hsa log`` consume them.
Positions are in metres and quaternions (x, y, z, w) in the mocap world frame, as Motive
streams them.
"""

from __future__ import annotations

from dataclasses import dataclass, field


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


# The MocapSource protocol lives with the run loop's other interfaces (hsa_cli.protocols);
# re-exported here, where sources and consumers have always found it.
from hsa_cli.protocols import MocapSource  # noqa: E402

__all__ = ["BodyPose", "MocapFrame", "MocapSource", "MocapStats"]
