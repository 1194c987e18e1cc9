"""``hsa ports``: Maestro detection and the Command Port rule."""

from __future__ import annotations

import json
from types import SimpleNamespace

from typer.testing import CliRunner

from hsa_cli.cli import ports as ports_mod
from hsa_cli.cli.app import app

runner = CliRunner()


def port(device, vid=None, pid=None, location=None, description="n/a", serial_number=None):
    return SimpleNamespace(
        device=device,
        vid=vid,
        pid=pid,
        location=location,
        description=description,
        serial_number=serial_number,
    )


LINUX_MAESTRO = [
    port("/dev/ttyACM1", 0x1FFB, 0x008A, "1-1.2:1.2", "Pololu Mini Maestro 12", "00123456"),
    port("/dev/ttyACM0", 0x1FFB, 0x008A, "1-1.2:1.0", "Pololu Mini Maestro 12", "00123456"),
    port("/dev/ttyUSB0", 0x0403, 0x6001, "1-1.3:1.0", "FT232R USB UART", "A50285BI"),
]


def test_linux_interface_zero_is_command_port():
    rows = ports_mod.describe_ports(LINUX_MAESTRO)
    by_dev = {r["device"]: r for r in rows}
    assert by_dev["/dev/ttyACM0"]["role"] == "command"
    assert by_dev["/dev/ttyACM1"]["role"] == "ttl"
    assert by_dev["/dev/ttyUSB0"]["maestro"] is False and by_dev["/dev/ttyUSB0"]["role"] is None
    assert by_dev["/dev/ttyACM0"]["model"] == "Mini Maestro 12"
    assert [r["device"] for r in rows] == ["/dev/ttyACM0", "/dev/ttyACM1", "/dev/ttyUSB0"]


def test_interface_beats_device_number():
    # Enumeration order can swap the ACM numbers; the USB interface still decides.
    swapped = [
        port("/dev/ttyACM0", 0x1FFB, 0x008A, "1-1:1.2", serial_number="1"),
        port("/dev/ttyACM1", 0x1FFB, 0x008A, "1-1:1.0", serial_number="1"),
    ]
    rows = {r["device"]: r["role"] for r in ports_mod.describe_ports(swapped)}
    assert rows == {"/dev/ttyACM0": "ttl", "/dev/ttyACM1": "command"}


def test_description_and_device_number_fallbacks():
    windows = [
        port(
            "COM4",
            0x1FFB,
            0x008B,
            None,
            "Pololu Mini Maestro 18-Channel USB Servo Controller TTL Port (COM4)",
            "9",
        ),
        port(
            "COM3",
            0x1FFB,
            0x008B,
            None,
            "Pololu Mini Maestro 18-Channel USB Servo Controller Command Port (COM3)",
            "9",
        ),
    ]
    rows = {r["device"]: r["role"] for r in ports_mod.describe_ports(windows)}
    assert rows == {"COM3": "command", "COM4": "ttl"}
    mac = [
        port("/dev/cu.usbmodem00123453", 0x1FFB, 0x0089, None, "Micro", "5"),
        port("/dev/cu.usbmodem00123451", 0x1FFB, 0x0089, None, "Micro", "5"),
    ]
    rows = {r["device"]: r["role"] for r in ports_mod.describe_ports(mac)}
    assert rows["/dev/cu.usbmodem00123451"] == "command"
    linux_names = [
        SimpleNamespace(
            device="/dev/ttyACM5",
            vid=0x1FFB,
            pid=0x008A,
            location=None,
            description="Pololu Mini Maestro 12",
            serial_number="7",
            interface="Pololu Mini Maestro 12-Channel TTL Port",
        ),
        SimpleNamespace(
            device="/dev/ttyACM6",
            vid=0x1FFB,
            pid=0x008A,
            location=None,
            description="Pololu Mini Maestro 12",
            serial_number="7",
            interface="Pololu Mini Maestro 12-Channel Command Port",
        ),
    ]
    rows = {r["device"]: r["role"] for r in ports_mod.describe_ports(linux_names)}
    assert rows == {"/dev/ttyACM5": "ttl", "/dev/ttyACM6": "command"}
    # Two Maestros: each gets its own Command Port.
    two = [
        port("/dev/ttyACM0", 0x1FFB, 0x008A, "1-1:1.0", serial_number="a"),
        port("/dev/ttyACM1", 0x1FFB, 0x008A, "1-1:1.2", serial_number="a"),
        port("/dev/ttyACM2", 0x1FFB, 0x008C, "1-2:1.0", serial_number="b"),
        port("/dev/ttyACM3", 0x1FFB, 0x008C, "1-2:1.2", serial_number="b"),
    ]
    roles = [r["role"] for r in ports_mod.describe_ports(two)]
    assert roles == ["command", "ttl", "command", "ttl"]


def test_cli_table_marks_command_port(monkeypatch):
    monkeypatch.setattr(ports_mod, "list_ports", lambda: LINUX_MAESTRO)
    result = runner.invoke(app, ["ports"])
    assert result.exit_code == 0, result.output
    assert "Command Port" in result.output
    assert "Maestro Command Port: /dev/ttyACM0" in result.output


def test_cli_json(monkeypatch):
    monkeypatch.setattr(ports_mod, "list_ports", lambda: LINUX_MAESTRO)
    result = runner.invoke(app, ["ports", "--json"])
    data = json.loads(result.stdout)
    assert data["command_ports"] == ["/dev/ttyACM0"]
    assert len(data["ports"]) == 3


def test_cli_no_ports_and_no_maestro(monkeypatch):
    monkeypatch.setattr(ports_mod, "list_ports", lambda: [])
    result = runner.invoke(app, ["ports"])
    assert result.exit_code == 0 and "No serial ports found" in result.output
    monkeypatch.setattr(ports_mod, "list_ports", lambda: [LINUX_MAESTRO[2]])
    result = runner.invoke(app, ["ports"])
    assert result.exit_code == 0 and "No Pololu Maestro found" in result.output


def test_cli_says_the_crc_setting_and_what_it_means(monkeypatch, tmp_path):
    from hsa_cli.model import builtin_text

    monkeypatch.setattr(ports_mod, "list_ports", lambda: LINUX_MAESTRO)
    result = runner.invoke(app, ["ports"])
    text = " ".join(result.output.split())
    assert "Serial CRC: off" in text and "one wrong bit" in text and "crc = true" in text
    data = json.loads(runner.invoke(app, ["ports", "--json"]).output)
    assert data["maestro_crc"] is False and "USB" in data["crc_note"]
    cfg = tmp_path / "rig.toml"
    cfg.write_text(builtin_text("rig.toml").replace("crc = false", "crc = true"))
    result = runner.invoke(app, ["ports", "--config", str(cfg)])
    assert "Serial CRC: on" in " ".join(result.output.split())
