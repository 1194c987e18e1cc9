"""``hsa move``: move the four servos to angles through the calibration."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from hsa_cli.cli.common import ConfigOpt, JsonOpt, console, print_json
from hsa_cli.errors import InputError
from hsa_cli.model import load_rig

PortOpt = Annotated[
    str | None,
    typer.Option(
        "--port",
        "-p",
        help="Maestro Command Port: a device path (/dev/ttyACM0), "
        "any pyserial URL, or 'sim' for an in-process simulated Maestro.",
        show_default=False,
    ),
]
# Rig time given to the simulated platform after the servos stop (creep: 0.3 s constant).
SIM_SETTLE_S = 3.0


def move(
    theta_a: Annotated[float, typer.Argument(help="Servo A angle in degrees.")],
    theta_b: Annotated[float, typer.Argument(help="Servo B angle in degrees.")],
    theta_c: Annotated[float, typer.Argument(help="Servo C angle in degrees.")],
    theta_d: Annotated[float, typer.Argument(help="Servo D angle in degrees.")],
    port: PortOpt = None,
    rig_flag: Annotated[
        str | None,
        typer.Option(
            "--rig",
            help="'sim': move the simulated rig's servos, wait for the platform to "
            "settle, and print where it went (true pose of P in B).",
            show_default=False,
        ),
    ] = None,
    config: ConfigOpt = None,
    speed_rpm: Annotated[
        float | None,
        typer.Option(
            "--speed-rpm",
            help="Shaft speed in RPM (default: the Maestro's full "
            "speed). Speeds the Maestro's speed units cannot make within 5 % are "
            "made by streaming targets at 50 Hz, which always waits.",
            show_default=False,
        ),
    ] = None,
    wait: Annotated[
        bool, typer.Option("--wait", help="Wait until the Maestro reports that no servo is moving.")
    ] = False,
    json_out: JsonOpt = False,
) -> None:
    """Move servos A B C D to the given angles (deg); prints the pulses sent.

    Angles and pulses are checked against the rig's limits before anything is sent.

    Any bit in the Maestro's error register afterwards exits non-zero, naming the bits.
    """
    from hsa_cli.backends import open_rig

    rig = load_rig(config)
    theta = [theta_a, theta_b, theta_c, theta_d]
    if port is None and rig_flag is None:
        raise InputError(
            "hsa move drives the servos: expected --port PORT (device path, "
            "pyserial URL or 'sim') or --rig sim"
        )
    truth = None
    # --port sim and hardware on the wall clock, as before; --rig sim on the fast clock
    with open_rig(
        port=port, rig_flag=rig_flag, rig=rig, need_mocap=False, real_time=rig_flag is None
    ) as handle:
        servos = handle.servos
        sim_rig = rig_flag == "sim"
        pulses = servos.move(theta, speed_rpm=speed_rpm, wait=wait or sim_rig)
        mode = servos.last_mode
        if sim_rig:
            assert handle.sim is not None  # --rig sim opens the simulated rig
            handle.clock.sleep(SIM_SETTLE_S)
            truth = handle.sim.ground_truth()
        reached = servos.positions_deg() if wait or sim_rig or mode == "host" else None
        link = servos.link_stats()
    where = port if rig_flag is None else "the simulated rig"
    if json_out:
        out: dict[str, Any] = {
            "port": port,
            "rig": rig_flag,
            "theta_deg": theta,
            "pulse_us": pulses,
            "channels": list(rig.channels),
            "speed_rpm": speed_rpm,
            "speed_mode": mode,
            "position_deg": reached,
            "link": link,
        }
        if truth is not None:
            out["sim_platform"] = {
                "position_mm": list(truth["position_mm"]),
                "quat_xyzw": list(truth["quat_xyzw"]),
                "lengths_mm": list(truth["lengths_mm"]),
                "true_theta_deg": list(truth["theta_deg"]),
            }
        print_json(out)
        return
    from rich.table import Table

    table = Table(
        "servo",
        "channel",
        "theta (deg)",
        "pulse sent (us)",
        *(["now (deg)"] if reached is not None else []),
    )
    for i, s in enumerate(rig.servos):
        cells = [s.name, str(s.channel), f"{theta[i]:.2f}", f"{pulses[i]:.2f}"]
        if reached is not None:
            cells.append(f"{reached[i]:.2f}")
        table.add_row(*cells)
    console.print(table)
    how = {
        "unlimited": "full speed",
        "maestro": f"{speed_rpm} RPM (Maestro speed limit)",
        "host": f"{speed_rpm} RPM (host-side stepping at 50 Hz)",
    }.get(mode, mode)
    console.print(f"moved on {where} at {how}; Maestro reports no errors")
    if link["retries"] or link["garbled_positions"]:
        console.print(
            f"the serial line needed {link['retries']} retries ({link['timeouts']} "
            f"timeouts, {link['garbled']} garbled replies, "
            f"{link['garbled_positions']} implausible positions re-read)"
        )
    if truth is not None:
        p = truth["position_mm"]
        lengths = ", ".join(f"{x:.2f}" for x in truth["lengths_mm"])
        console.print(
            f"simulated platform after {SIM_SETTLE_S:g} s: P in B at "
            f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm; HSA lengths {lengths} mm"
        )


def register(app: typer.Typer) -> None:
    app.command("move")(move)
