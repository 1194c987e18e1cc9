"""``hsa move``: move the four servos to angles through the calibration."""

from __future__ import annotations

from typing import Annotated

import typer

from hsa_cli.cli.common import ConfigOpt, JsonOpt, console, print_json
from hsa_cli.hardware.servos import open_servos
from hsa_cli.model import load_rig
from hsa_cli.sim.clock import RealClock

PortOpt = Annotated[
    str,
    typer.Option("--port", "-p", help="Maestro Command Port: a device path (/dev/ttyACM0), "
                 "any pyserial URL, or 'sim' for an in-process simulated Maestro."),
]


def move(
    theta_a: Annotated[float, typer.Argument(help="Servo A angle in degrees.")],
    theta_b: Annotated[float, typer.Argument(help="Servo B angle in degrees.")],
    theta_c: Annotated[float, typer.Argument(help="Servo C angle in degrees.")],
    theta_d: Annotated[float, typer.Argument(help="Servo D angle in degrees.")],
    port: PortOpt,
    config: ConfigOpt = None,
    speed_rpm: Annotated[
        float | None,
        typer.Option("--speed-rpm", help="Shaft speed in RPM (default: the Maestro's full "
                     "speed). Speeds the Maestro's speed units cannot make within 5 % are "
                     "made by streaming targets at 50 Hz, which always waits.",
                     show_default=False),
    ] = None,
    wait: Annotated[bool, typer.Option("--wait", help="Wait until the Maestro reports that "
                                       "no servo is moving.")] = False,
    json_out: JsonOpt = False,
) -> None:
    """Move servos A B C D to the given angles (deg); prints the pulses sent.

    Angles and pulses are checked against the rig's limits before anything is sent.

    Any bit in the Maestro's error register afterwards exits non-zero, naming the bits.
    """
    rig = load_rig(config)
    theta = [theta_a, theta_b, theta_c, theta_d]
    with open_servos(port, rig, RealClock()) as servos:
        pulses = servos.move(theta, speed_rpm=speed_rpm, wait=wait)
        mode = servos.last_mode
        reached = servos.positions_deg() if wait or mode == "host" else None
    if json_out:
        print_json({"port": port, "theta_deg": theta, "pulse_us": pulses,
                    "channels": list(rig.channels), "speed_rpm": speed_rpm,
                    "speed_mode": mode, "position_deg": reached})
        return
    from rich.table import Table

    table = Table("servo", "channel", "theta (deg)", "pulse sent (us)",
                  *(["now (deg)"] if reached is not None else []))
    for i, s in enumerate(rig.servos):
        cells = [s.name, str(s.channel), f"{theta[i]:.2f}", f"{pulses[i]:.2f}"]
        if reached is not None:
            cells.append(f"{reached[i]:.2f}")
        table.add_row(*cells)
    console.print(table)
    how = {"unlimited": "full speed",
           "maestro": f"{speed_rpm} RPM (Maestro speed limit)",
           "host": f"{speed_rpm} RPM (host-side stepping at 50 Hz)"}.get(mode, mode)
    console.print(f"moved on {port} at {how}; Maestro reports no errors")


def register(app: typer.Typer) -> None:
    app.command("move")(move)
