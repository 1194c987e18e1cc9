"""The simulated rig: ONE twin wired to a Maestro emulator and an in-process mocap source.

``SimRig(rig, sim_config, clock)``:

* ``sim_rig.port_url`` is the ``hsasim://`` pyserial URL of its Maestro emulator, so the real
  driver (``open_servos(sim_rig.port_url, rig, clock)``) commands the twin's servos;
* ``sim_rig.mocap`` is a :class:`~hsa_cli.mocap.MocapSource` of the twin's base and platform
  rigid bodies (frames named ``rig.base_body`` / ``rig.platform_body``).

On a :class:`~hsa_cli.clock.FastClock` the physics is stepped by a clock listener, at a
fixed tick, whenever anyone sleeps; ``mocap.poll(timeout_s)`` itself advances the clock until
a frame has arrived (or the timeout passed), so consumer loops are the same for sim and
hardware. On any other clock (the wall clock) a background thread steps the physics in real
time.

Timing: physics ticks at ``physics.tick_hz``; mocap frame ``n`` is exposed at
``t0 + n / rate_hz`` (``motive_time_s = n / rate_hz``) from the latest physics state, and
becomes available to ``poll`` at ``host_time_s = exposure + latency_s``. On the fast clock
the emulator's output pulse is read at each tick's own time (through a clock view), so
Maestro speed/acceleration ramps reach the servos as they would in real time. Ticks at
which nothing can have changed the outputs (no byte, no ramp, within REREAD_TICKS of the
last read) skip the read, and while the twin coasts they go straight to
:meth:`~hsa_cli.sim.twin.Twin.coast_tick` (what ``Twin.step`` would do).
"""

from __future__ import annotations

import collections
import contextlib
import math
import threading
from typing import Any

from hsa_cli.clock import Clock, FastClock, RealClock
from hsa_cli.errors import InputError
from hsa_cli.mocap import BodyDescription, MocapFrame, MocapStats
from hsa_cli.model import Rig
from hsa_cli.sim.config import SimConfig, load_sim_config
from hsa_cli.sim.twin import MocapModel, Twin

# Frames kept for a consumer that does not poll (six minutes at 120 Hz, ~50 MB: enough for
# a blocking host-stepped move at 0.15 RPM); older ones are dropped and counted, like a
# socket buffer overflowing.
MAX_QUEUED_FRAMES = 43_200
# The Motive ids of the twin's rigid bodies (sim.twin.MocapModel numbers them so).
BASE_BODY_ID = 1
PLATFORM_BODY_ID = 2
# Re-read the emulator's outputs at least this often even when no byte arrived (ticks).
REREAD_TICKS = 12


class _TickClock:
    """The emulator's view of time: the rig's clock, or a tick's own time while the fast
    clock's listener steps the physics through an interval."""

    def __init__(self, clock: Clock) -> None:
        self.base = clock
        self.override: float | None = None

    def now(self) -> float:
        o = self.override
        return self.base.now() if o is None else o

    def sleep(self, dt_s: float) -> None:
        self.base.sleep(dt_s)


class SimMocapSource:
    """The twin's motion capture as a MocapSource (see module doc for timing)."""

    def __init__(self, sim: SimRig) -> None:
        self._sim = sim
        self.stats = MocapStats()
        self.closed = False

    def body_names(self) -> list[str]:
        return [self._sim.rig.base_body, self._sim.rig.platform_body]

    def body_descriptions(self) -> list[BodyDescription]:
        """The twin's two rigid bodies (the base and the platform, ids as its frames carry
        them); the simulator describes no markers."""
        return [
            BodyDescription(self._sim.rig.base_body, BASE_BODY_ID),
            BodyDescription(self._sim.rig.platform_body, PLATFORM_BODY_ID),
        ]

    def poll(self, timeout_s: float = 0.0) -> list[MocapFrame]:
        """Frames that arrived since the last call, oldest first; waits (on the rig's clock)
        up to ``timeout_s`` for at least one."""
        return self._sim._poll(max(0.0, float(timeout_s)))

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> SimMocapSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SimRig:
    """One simulated rig (twin + Maestro emulator + mocap source) on one clock."""

    def __init__(
        self,
        rig: Rig,
        sim_config: SimConfig | None = None,
        clock: Clock | None = None,
        *,
        frames: str | None = None,
    ) -> None:
        from hsa_cli.hardware.servos import sim_home_us
        from hsa_cli.sim.maestro_emulator import MaestroEmulator
        from hsa_cli.sim.serial_sim import register_emulator

        cfg = sim_config if sim_config is not None else load_sim_config()
        if frames is not None:
            if frames not in ("model", "motive"):
                raise InputError(f"sim rigid-body frames {frames!r}, expected 'model' or 'motive'")
            cfg = cfg.replace(frames=frames)
        self.rig = rig
        self.config = cfg
        self.clock: Clock = clock if clock is not None else FastClock()
        self.fast = isinstance(self.clock, FastClock)
        self.twin = Twin(cfg, rig.channels)
        self.mocap_model = MocapModel(cfg, self.twin, rig.base_body, rig.platform_body)
        self._view = _TickClock(self.clock)
        n = max(12, max(rig.channels) + 1)
        self.emulator = MaestroEmulator(
            self._view,
            n_channels=n,
            device_number=rig.maestro_device_number,
            crc=rig.maestro_crc,
            home_us=sim_home_us(rig, n),
        )
        self.port_url = register_emulator(self.emulator)
        self.mocap = SimMocapSource(self)
        self._channels = rig.channels
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self.t0_s = self.clock.now()
        self._tick_dt = 1.0 / cfg.tick_hz
        self._frame_dt = 1.0 / cfg.mocap_rate_hz
        self._latency = cfg.mocap_latency_s
        self._ticks = 0
        self._frames = 0  # next frame index to expose
        self._pending: collections.deque[MocapFrame] = collections.deque()
        self._pulses = [0.0] * 4
        self._rx_seen = -1
        self._ramping = True
        self._read_tick = 0
        self._closed = False
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        if isinstance(self.clock, FastClock):  # == self.fast
            self.clock.on_advance(self._on_advance)
            self._advance(self.t0_s)  # frame 0 exists at the start
        else:
            self._stop = threading.Event()
            self._advance(self.t0_s)
            self._thread = threading.Thread(
                target=self._run_real_time, name="hsa-sim-rig", daemon=True
            )
            self._thread.start()

    # -- ground truth -----------------------------------------------------------------
    def true_shaft_angle_deg(self, channel: int) -> float:
        """Ground truth: the shaft angle (deg) of the servo on Maestro ``channel``."""
        with self._lock:
            return self.twin.true_shaft_angle_deg(channel)

    def ground_truth(self) -> dict[str, Any]:
        """Current true state: shaft angles, free/arc/observed lengths (mm), pose of P in B
        (mm, quaternion xyzw), arc parameters, the platform's yaw (rad) and the
        handedness-signed angle sum tau (deg), and the sim time (s since start)."""
        with self._lock:
            t = self.twin
            pos, q = t.pose_in_base()
            kappa, phi, s = t.arc_parameters()
            return {
                "time_s": t.time_s,
                "theta_deg": list(t.theta_deg),
                "free_lengths_mm": t.free_lengths_mm(),
                "arc_lengths_mm": t.arc_lengths_mm(),
                "lengths_mm": t.true_lengths_mm(),
                "position_mm": pos,
                "quat_xyzw": q,
                "kappa_per_mm": kappa,
                "phi_rad": phi,
                "s_mm": s,
                "yaw_rad": t.configuration[3],
                "tau_deg": sum(h * th for h, th in zip(t.handedness, t.theta_deg, strict=True)),
                "moving": any(t.moving),
            }

    def rigid_body_offsets(self) -> dict[str, dict[str, list[float]]]:
        """The [mocap.base_offset]/[mocap.platform_offset] values rig.toml needs for the
        configured rigid-body placement (zero/identity for frames = "model")."""
        return self.mocap_model.rigid_body_offsets()

    # -- stepping ---------------------------------------------------------------------
    def _on_advance(self, t_from_s: float, t_to_s: float) -> None:
        self._advance(t_to_s)

    def _advance(self, t_to_s: float) -> None:
        """Step physics ticks and expose frames, in time order, up to ``t_to_s``."""
        with self._lock:
            if self._closed:
                return
            twin = self.twin
            step = twin.step
            coast_tick = twin.coast_tick
            read = self._read_pulses
            model = self.mocap_model
            sample = model.sample
            bname, pname = model.base_name, model.platform_name
            emu = self.emulator
            rx_log = emu.rx_log
            chans = self._channels
            pending = self._pending
            append = pending.append
            stats = self.mocap.stats
            t0, tdt, fdt, lat = self.t0_s, self._tick_dt, self._frame_dt, self._latency
            view = self._view if self.fast else None
            ticks, frames = self._ticks, self._frames
            t_tick = t0 + (ticks + 1) * tdt
            t_frame = t0 + frames * fdt
            try:
                while True:
                    if t_tick <= t_frame:
                        if t_tick > t_to_s:
                            break
                        if (
                            not self._ramping
                            and ticks - self._read_tick < REREAD_TICKS
                            and len(rx_log) == self._rx_seen
                        ):
                            # nothing can have changed the outputs: _read_pulses would
                            # return the last pulses, so the emulator's clock is not needed
                            pulses = self._pulses
                            co = twin._coast
                            if co is not None and co.ok and tdt == co.dt and pulses == co.pulses:
                                coast_tick()  # what step() would do, without its checks
                            else:
                                step(tdt, pulses)
                        else:
                            if view is not None:
                                view.override = t_tick
                            self._ticks = ticks
                            step(tdt, read(emu, chans))
                        ticks += 1
                        t_tick = t0 + (ticks + 1) * tdt
                    else:
                        if t_frame > t_to_s:
                            break
                        sample_ = sample(frames, twin)
                        if sample_ is None:
                            stats.dropped_frames += 1
                        else:
                            base, plat = sample_
                            if not base.tracking_valid:
                                stats.untracked_samples += 1
                            if not plat.tracking_valid:
                                stats.untracked_samples += 1
                            append(
                                MocapFrame(
                                    frames, frames * fdt, t_frame + lat, {bname: base, pname: plat}
                                )
                            )
                            if len(pending) > MAX_QUEUED_FRAMES:
                                pending.popleft()
                                stats.dropped_frames += 1
                        frames += 1
                        t_frame = t0 + frames * fdt
            finally:
                self._ticks = ticks
                self._frames = frames
                if view is not None:
                    view.override = None
            if self._pending and not self.fast:
                self._cond.notify_all()

    def _read_pulses(self, emu: Any, chans: tuple[int, ...]) -> list[float]:
        """The emulator's output pulses now. Reading four channels costs more than the rest
        of a tick, so it is skipped while nothing can have changed them: no byte arrived,
        no ramp is running, and less than REREAD_TICKS since the last read (a bound for
        changes without bytes, e.g. injected errors sending channels home)."""
        rx = len(emu.rx_log)
        if (
            rx == self._rx_seen
            and not self._ramping
            and self._ticks - self._read_tick < REREAD_TICKS
        ):
            return self._pulses
        pulses = [emu.position_us(c) for c in chans]
        self._ramping = pulses != self._pulses or emu.moving
        self._pulses = pulses
        self._rx_seen = rx
        self._read_tick = self._ticks
        return pulses

    def _ready(self, now: float) -> list[MocapFrame]:
        out = []
        p = self._pending
        while p and p[0].host_time_s <= now:
            out.append(p.popleft())
        self.mocap.stats.frames += len(out)
        return out

    def _poll(self, timeout_s: float) -> list[MocapFrame]:
        clock = self.clock
        deadline = clock.now() + timeout_s
        if self.fast:
            pending = self._pending
            advance_to = clock.advance_to  # type: ignore[attr-defined]
            while True:
                now = clock.now()
                if pending and pending[0].host_time_s <= now:
                    with self._lock:
                        return self._ready(now)
                if now >= deadline or self._closed:
                    return []
                if pending:
                    nxt = pending[0].host_time_s
                else:
                    nxt = self.t0_s + self._frames * self._frame_dt + self._latency
                advance_to(min(max(nxt, now), deadline))
        with self._cond:
            while True:
                if self.error is not None:
                    raise self.error
                now = clock.now()
                ready = self._ready(now)
                if ready or now >= deadline or self._closed:
                    return ready
                wait = deadline - now
                if self._pending:
                    wait = min(wait, max(self._pending[0].host_time_s - now, 0.0005))
                self._cond.wait(wait)

    def _run_real_time(self) -> None:
        clock = self.clock
        try:
            while not self._stop.is_set():
                self._advance(clock.now())
                with self._lock:
                    t_next = min(
                        self.t0_s + (self._ticks + 1) * self._tick_dt,
                        self.t0_s + self._frames * self._frame_dt,
                    )
                    if self._pending:
                        t_next = min(t_next, self._pending[0].host_time_s)
                    self._cond.notify_all()
                delay = t_next - clock.now()
                if delay > 0:
                    self._stop.wait(min(delay, 0.05))
        except BaseException as exc:  # surface it to the consumer instead of dying silently
            self.error = exc
            with self._cond:
                self._cond.notify_all()

    # -- lifetime ---------------------------------------------------------------------
    @property
    def sim_time_s(self) -> float:
        """Seconds of simulated physics since the start."""
        return self._ticks * self._tick_dt

    def close(self) -> None:
        from hsa_cli.sim.serial_sim import unregister_emulator

        if self._closed:
            return
        with self._lock:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
        with contextlib.suppress(Exception):
            unregister_emulator(self.port_url)
        self.mocap.close()

    def __enter__(self) -> SimRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def real_time_ratio(sim: SimRig, wall_start_s: float, wall_now_s: float) -> float:
    """Simulated seconds per wall second since ``wall_start_s`` (for checks and status)."""
    dt = wall_now_s - wall_start_s
    return math.nan if dt <= 0 else sim.sim_time_s / dt


__all__ = ["SimRig", "SimMocapSource", "RealClock", "FastClock", "real_time_ratio"]
