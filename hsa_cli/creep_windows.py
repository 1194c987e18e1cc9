"""The creep decay windows of a sweep recording, for ``hsa fit --creep auto``.

After each settled state's move only creep moves the platform: :func:`decay_windows` cuts
the platform position in B from the move's end to the next move out of a recording (its
frames and ``hsa.SweepState`` summaries, states replaced by ``hsa merge`` included), and
:mod:`hsa_cli.creep` (pure numpy) fits them. This module is the adapter between the two
layers: it reads a :class:`hsa_cli.recording.Recording`, the core does not.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hsa_cli.creep import MOVE_MARGIN_S, DecayWindow, move_end_s


def decay_windows(rec: Any, rig: Any, speed_rpm: float | None = None) -> list[DecayWindow]:
    """Every settled state of a sweep recording with frames after its move: the platform
    position in B from the move's end (+ MOVE_MARGIN_S) to the next state's command (or
    the state's ``t_end_s``, whichever is later).

    States are taken in the order they were run (``t_start_s``); the first has no known
    previous position and is skipped. ``speed_rpm``: the servos' speed during the sweep's
    moves (None: the sweep's ``/servo/targets`` speed, else the HS-785HB's top speed).
    Empty when the recording has no frames of both bodies (``--log-frames none``).
    """
    from hsa_cli import kinematics
    from hsa_cli.evaluation import paired_indices
    from hsa_cli.recording.merge import REPLACED_TOPIC
    from hsa_cli.sweep import NOMINAL_FULL_SPEED_RPM

    bodies = rec.bodies()
    if rig.base_body not in bodies or rig.platform_body not in bodies:
        return []
    b, p = rec.pose(rig.base_body), rec.pose(rig.platform_body)
    if len(b.time_s) == 0 or len(p.time_s) == 0:
        return []
    ib, ip = paired_indices(b.frame_number, p.frame_number)
    if np.any(b.frame_number < 0) or np.any(p.frame_number < 0):
        ib, ip = paired_indices(np.round(b.time_s * 1e6), np.round(p.time_s * 1e6))
    t = np.asarray(b.time_s, float)[ib]
    good = np.asarray(b.tracking_valid, bool)[ib] & np.asarray(p.tracking_valid, bool)[ip]
    bp, bq = np.asarray(b.position_m, float)[ib] * 1000.0, np.asarray(b.quat_xyzw, float)[ib]
    pp, pq = np.asarray(p.position_m, float)[ip] * 1000.0, np.asarray(p.quat_xyzw, float)[ip]
    good &= np.isfinite(bp).all(1) & np.isfinite(pp).all(1) & np.isfinite(bq).all(1)
    good &= np.isfinite(pq).all(1) & np.isfinite(t)
    t, bp, bq, pp, pq = t[good], bp[good], bq[good], pp[good], pq[good]
    if t.size == 0:
        return []
    order = np.argsort(t, kind="stable")
    t, bp, bq, pp, pq = t[order], bp[order], bq[order], pp[order], pq[order]
    _rot, pos = kinematics.relative_pose(bp, bq, pp, pq, rig.base_offset, rig.platform_offset)
    if speed_rpm is None:
        sp = rec.servo_targets.speed_rpm if len(rec.servo_targets) else np.array([])
        sp = sp[np.isfinite(sp) & (sp > 0)]
        speed_rpm = float(np.max(sp)) if sp.size else NOMINAL_FULL_SPEED_RPM
    # every state that was run: in a merged file (hsa merge) the states a later piece
    # re-recorded are on their own topic, and they rested (and crept) all the same
    ran = list(rec.sweep_states)
    if rec.has_topic(REPLACED_TOPIC):
        ran += [m for m in rec.messages(REPLACED_TOPIC) if isinstance(m, dict)]
    states = [
        s
        for s in ran
        if isinstance(s.get("t_start_s"), int | float) and isinstance(s.get("theta_deg"), list)
    ]
    states.sort(key=lambda s: float(s["t_start_s"]))
    # a merged file (hsa merge): each piece's first state has no known previous pose and a
    # piece's last rest ends with that piece, as in the piece read on its own
    breaks = merged_piece_ends_s(rec.metadata)
    out: list[DecayWindow] = []
    prev: np.ndarray | None = None
    for k, st in enumerate(states):
        theta = np.asarray(st["theta_deg"], dtype=float)
        if k and _crosses(breaks, states[k - 1], st):
            prev = None
        if (
            prev is not None
            and st.get("status") == "settled"
            and isinstance(st.get("t_end_s"), int | float)
            and theta.shape == (4,)
        ):
            t0 = move_end_s(st, prev, float(speed_rpm)) + MOVE_MARGIN_S
            # the platform rests until the next move is commanded (frames of "all")
            t1 = float(st["t_end_s"])
            if k + 1 < len(states) and not _crosses(breaks, st, states[k + 1]):
                t1 = max(t1, float(states[k + 1]["t_start_s"]))
            i0 = int(np.searchsorted(t, t0, side="left"))
            i1 = int(np.searchsorted(t, t1, side="left"))
            if i1 > i0:
                out.append(DecayWindow(int(st.get("index", -1)), t[i0:i1], pos[i0:i1]))
        if theta.shape == (4,):
            prev = theta
    return out


def merged_piece_ends_s(meta: dict[str, Any]) -> list[float]:
    """The last log times (s) of a merged file's sweep pieces but the latest, from its
    ``merged_from`` metadata (hsa merge); empty for any other file."""
    import json

    try:
        pieces = json.loads(meta.get("merged_from", "[]"))
    except ValueError:
        return []
    if not isinstance(pieces, list):
        return []
    ends = sorted(
        float(p["last_time_s"])
        for p in pieces
        if isinstance(p, dict)
        and p.get("sweep_piece")
        and isinstance(p.get("last_time_s"), int | float)
    )
    return ends[:-1]


def _crosses(breaks: list[float], a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether a piece of a merged file ends between states ``a`` and ``b``."""
    ta, tb = float(a["t_start_s"]), float(b["t_start_s"])
    return any(ta <= x < tb for x in breaks)
