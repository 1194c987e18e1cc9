"""Running a calibration (`hsa calibrate`): the points found on the servos, and the fits.

:func:`reference_points` drives the servos: for each wanted angle, a secant iteration on
the pulse until the servo's true angle (from a ``Reference``: the simulated rig's shaft,
or any callable channel -> degrees) meets it, every pulse confined to the servo's window by
the driver. :func:`fits_and_calibrations` turns points into the per-servo lines
(:mod:`hsa_cli.calibration`, pure). The command (cli/calibrate.py) parses, calls, prints.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from hsa_cli.calibration import (
    CalibrationFit,
    CalPoint,
    ServoCalibration,
    calibration_from_fit,
    fit_pulse_vs_angle,
    group_points,
)
from hsa_cli.clock import Clock
from hsa_cli.model import Rig

Reference = Callable[[int], float]  # Maestro channel -> true shaft angle in deg


class JoggingServos(Protocol):
    """What the search needs of the servos (``hsa_cli.hardware.servos.ServoArray``)."""

    def jog_pulse(self, name: str, pulse_us: float) -> float: ...

    def wait_until_still(self, timeout_s: float = 30.0) -> None: ...


def reference_points(
    servos: JoggingServos,
    rig: Rig,
    names: Sequence[str],
    angles: Sequence[float],
    reference: Reference,
    clock: Clock,
    *,
    settle_s: float = 1.0,
    max_iterations: int = 12,
) -> list[CalPoint]:
    """Find, by secant iteration on the pulse, where each servo's true angle (from
    ``reference``) meets each wanted angle; record (true angle, pulse) points."""
    points: list[CalPoint] = []
    for name in names:
        s = rig.servo(name)
        tol_deg = 0.125 / abs(s.us_per_deg)  # half a quarter-us
        for angle in angles:
            slope = s.us_per_deg
            pulse = float(np.clip(s.pulse_from_theta(angle), s.pulse_min_us, s.pulse_max_us))
            prev: tuple[float, float] | None = None
            for _ in range(max_iterations):
                sent = servos.jog_pulse(name, pulse)
                servos.wait_until_still(30.0)
                clock.sleep(settle_s)  # let the shaft itself arrive
                true_deg = float(reference(s.channel))
                if abs(true_deg - angle) <= tol_deg:
                    break
                if prev is not None and prev[1] != true_deg and prev[0] != sent:
                    secant = (sent - prev[0]) / (true_deg - prev[1])
                    if np.sign(secant) == np.sign(s.us_per_deg):
                        slope = secant
                prev = (sent, true_deg)
                pulse = float(
                    np.clip(sent + (angle - true_deg) * slope, s.pulse_min_us, s.pulse_max_us)
                )
                if round(pulse * 4) == round(sent * 4):
                    break  # a quarter-us is the Maestro's resolution
            # The point is what was measured at the pulse last sent, wherever it landed.
            points.append(CalPoint(name, true_deg, sent))
    return points


def fits_and_calibrations(
    points: Sequence[CalPoint], names: Sequence[str], rig: Rig, margin_deg: float, keep_window: bool
) -> tuple[dict[str, CalibrationFit], dict[str, ServoCalibration]]:
    """One least-squares line per servo through its points, and the ``[servos.NAME]``
    calibration it gives (the pulse window from the angle range and ``margin_deg``, or the
    rig's own window with ``keep_window``)."""
    grouped = group_points(points)
    fits: dict[str, CalibrationFit] = {}
    cals: dict[str, ServoCalibration] = {}
    for name in names:
        pts = grouped.get(name, [])
        fit = fit_pulse_vs_angle([p.theta_deg for p in pts], [p.pulse_us for p in pts], name)
        s = rig.servo(name)
        window = (s.pulse_min_us, s.pulse_max_us) if keep_window else None
        fits[name] = fit
        cals[name] = calibration_from_fit(
            fit, rig.theta_min_deg, rig.theta_max_deg, margin_deg, window
        )
    return fits, cals
