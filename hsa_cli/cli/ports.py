"""``hsa ports``: list serial ports and mark Pololu Maestros and their Command Port.

A Maestro on USB shows up as two serial ports (USB Dual Port mode): the *Command Port*
(USB interface 0, the one the tool talks to) and the *TTL Port* (interface 2). The rule used
to tell them apart, first match wins:

1. the port's description or USB interface string names it ("... Command Port" /
   "... TTL Port", as on Windows);
2. the USB interface number in the port's location (Linux: ``1-1.2:1.0`` -> interface 0):
   the lower-numbered interface of the two is the Command Port;
3. otherwise, of the ports of one Maestro (same USB serial number), the lower-numbered
   device (``/dev/ttyACM0`` before ``/dev/ttyACM1``) is the Command Port.

It also says whether the rig file sends the Maestro's serial CRC and what that means (the
decision is in docs/maestro.md, "Serial CRC": off by default, as the Maestro ships and as
USB itself checks every packet; on for a TTL serial link).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import Any

import typer
from serial.tools import list_ports as _list_ports

from hsa_cli.cli.common import ConfigOpt, JsonOpt, console, print_json

POLOLU_VID = 0x1FFB
MAESTRO_MODELS = {
    0x0089: "Micro Maestro 6",
    0x008A: "Mini Maestro 12",
    0x008B: "Mini Maestro 18",
    0x008C: "Mini Maestro 24",
}

# Injectable for tests: returns pyserial ListPortInfo-like objects.
list_ports = _list_ports.comports


def _interface_number(port: Any) -> int | None:
    location = getattr(port, "location", None) or ""
    match = re.search(r":\d+\.(\d+)$", location)
    return int(match.group(1)) if match else None


def _device_key(device: str) -> tuple[str, int]:
    match = re.match(r"^(.*?)(\d+)$", device)
    return (match.group(1), int(match.group(2))) if match else (device, -1)


def describe_ports(ports: Iterable[Any]) -> list[dict[str, Any]]:
    """One dict per port (device, description, interface_name, vid, pid, serial_number,
    location, interface (USB interface number), maestro, model, role) with role
    "command"/"ttl" for Maestro ports."""
    rows = []
    for p in ports:
        vid = getattr(p, "vid", None)
        pid = getattr(p, "pid", None)
        is_maestro = vid == POLOLU_VID and (pid in MAESTRO_MODELS or pid is None)
        rows.append(
            {
                "device": p.device,
                "description": getattr(p, "description", "") or "",
                # pyserial's USB interface string (Linux sysfs), when the descriptor has one.
                "interface_name": getattr(p, "interface", None),
                "vid": vid,
                "pid": pid,
                "serial_number": getattr(p, "serial_number", None),
                "location": getattr(p, "location", None),
                "interface": _interface_number(p),
                "maestro": is_maestro,
                "model": MAESTRO_MODELS.get(pid) if is_maestro and pid is not None else None,
                "role": None,
            }
        )
    groups: dict[Any, list[dict[str, Any]]] = {}
    for row in rows:
        if row["maestro"]:
            groups.setdefault(row["serial_number"], []).append(row)
    for group in groups.values():
        unresolved = []
        for row in group:
            text = f"{row['description']} {row['interface_name'] or ''}".lower()
            if "command port" in text:
                row["role"] = "command"
            elif "ttl port" in text:
                row["role"] = "ttl"
            else:
                unresolved.append(row)
        if not unresolved:
            continue
        if all(r["interface"] is not None for r in unresolved):
            ordered = sorted(unresolved, key=lambda r: r["interface"])
        else:
            ordered = sorted(unresolved, key=lambda r: _device_key(r["device"]))
        if not any(r["role"] == "command" for r in group):
            ordered[0]["role"] = "command"
            ordered = ordered[1:]
        for row in ordered:
            row["role"] = "ttl"
    return sorted(rows, key=lambda r: _device_key(r["device"]))


CRC_ON_NOTE = (
    "each command carries a CRC-7 byte; a corrupted command is dropped and "
    "flagged (serial CRC error) instead of obeyed. The Maestro's Enable CRC "
    "(Maestro Control Center, Serial Settings) must be on too"
)
CRC_OFF_NOTE = (
    "fine on the USB Command Port (USB checks and resends every packet). On a TTL "
    "serial link one wrong bit can change a command's target or channel "
    "unnoticed: enable CRC there (Maestro Control Center: Enable CRC, and "
    "[maestro] crc = true); see docs/maestro.md"
)


def crc_advice(crc: bool) -> str:
    """One line on the rig's serial CRC setting and what it means."""
    return CRC_ON_NOTE if crc else CRC_OFF_NOTE


def ports(config: ConfigOpt = None, json_out: JsonOpt = False) -> None:
    """List serial ports; mark Pololu Maestros (USB vendor 0x1FFB) and their Command Port.

    Also says whether the rig file sends the Maestro's serial CRC ([maestro] crc)."""
    from hsa_cli.model import load_rig

    rig = load_rig(config)
    rows = describe_ports(list_ports())
    if json_out:
        print_json(
            {
                "ports": rows,
                "command_ports": [r["device"] for r in rows if r["role"] == "command"],
                "maestro_crc": rig.maestro_crc,
                "rig": rig.source,
                "crc_note": crc_advice(rig.maestro_crc),
            }
        )
        return
    crc_line = (
        f"Serial CRC: {'on' if rig.maestro_crc else 'off'} ([maestro] crc in "
        f"{rig.source}): {crc_advice(rig.maestro_crc)}"
    )
    if not rows:
        console.print(
            "No serial ports found. Is the Maestro plugged in (USB) and powered? "
            "Use --port sim for the simulated rig."
        )
        console.print(crc_line, highlight=False, markup=False)
        return
    from rich.table import Table

    table = Table("device", "description", "USB id", "Maestro")
    for r in rows:
        usb = (
            f"{r['vid']:04x}:{r['pid']:04x}"
            if r["vid"] is not None and r["pid"] is not None
            else "-"
        )
        mark = ""
        if r["maestro"]:
            mark = f"{r['model'] or 'Maestro'}: " + (
                "[bold green]Command Port (use this)[/]" if r["role"] == "command" else "TTL Port"
            )
        table.add_row(r["device"], r["description"], usb, mark)
    console.print(table)
    commands = [r["device"] for r in rows if r["role"] == "command"]
    if commands:
        console.print(f"Maestro Command Port: {', '.join(commands)} (pass it as --port)")
    else:
        console.print(
            "No Pololu Maestro found (USB vendor 0x1FFB). Check the cable, or "
            "use --port sim for the simulated rig."
        )
    console.print(crc_line, highlight=False, markup=False)


def register(app: typer.Typer) -> None:
    app.command("ports")(ports)
