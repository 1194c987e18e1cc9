"""`hsa mocap bodies`: against the NatNet emulator over loopback, the simulated rig, real
Motive packets, missing bodies and bad input."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hsa_cli.cli.app import app
from hsa_cli.hardware import natnet_packets as P
from hsa_cli.hardware.natnet import NatNetClient
from hsa_cli.mocap import BodyDescription, BodyPose, BodySurvey, MocapFrame
from hsa_cli.protocols import DescribedMocapSource
from hsa_cli.sim.natnet_server import NatNetServer

runner = CliRunner()
CAPTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "natnet-captures"


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


class Feed:
    """The emulator's live source: base always tracked (0.1 mm error), platform tracked in
    every other frame, and whatever else is in ``extra``."""

    def __init__(self, extra=()):
        self.n = 0
        self.extra = list(extra)

    def __call__(self):
        self.n += 1
        return [
            BodyPose("base", 1, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0), True, 0.0001),
            BodyPose("platform", 2, (0.1, 0.2, 0.425), (0.0, 0.0, 0.0, 1.0), self.n % 2 == 0),
            *self.extra,
        ]


def test_emulator_over_loopback_lists_bodies_tracking_and_modeldef(tmp_path):
    bodies = [(1, "base"), (2, "platform"), (3, "wand")]  # the wand is in no frame
    with NatNetServer(Feed(), bodies=bodies, rate_hz=200.0) as server:
        r = run("mocap", "bodies", "--mocap", server.url, "--seconds", 0.5, "--json")
        requests = server.requests[P.NAT_REQUEST_MODELDEF]
    assert r.exit_code == 0, r.output
    assert requests >= 1  # the model list was asked for
    obj = json.loads(r.stdout)
    assert obj["frames"] > 10
    assert obj["server"]["application"] == "Motive" and obj["server"]["natnet"] == "4.1"
    got = {b["name"]: b for b in obj["bodies"]}
    assert list(got) == ["base", "platform", "wand"]  # MODELDEF order
    base, plat, wand = got["base"], got["platform"], got["wand"]
    assert base["id"] == 1 and base["role"] == "base" and base["state"] == "tracked"
    assert base["markers"] == 3 and base["described"] is True
    assert base["fraction_tracked"] == pytest.approx(1.0, abs=0.05)
    assert base["mean_error_mm"] == pytest.approx(0.1)
    assert base["position_mm"] == pytest.approx([100.0, 200.0, 300.0])
    assert plat["id"] == 2 and plat["state"] in ("tracked", "lost")
    assert 0.3 < plat["fraction_tracked"] < 0.7
    assert plat["position_mm"] == pytest.approx([100.0, 200.0, 425.0])
    assert wand["state"] == "not streamed" and wand["fraction_tracked"] == 0.0
    assert wand["position_mm"] is None and wand["mean_error_mm"] is None
    assert obj["missing"] == [] and obj["not_tracked"] == []


def test_missing_rig_body_is_named(tmp_path):
    feed = Feed()
    bodies = [(1, "base"), (7, "Wand")]
    with NatNetServer(
        lambda: (
            [p for p in feed() if p.name == "base"]
            + [BodyPose("Wand", 7, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), False)]
        ),
        bodies=bodies,
    ) as server:
        r = run("mocap", "bodies", "--mocap", server.url, "--seconds", 0.3)
        rj = run("mocap", "bodies", "--mocap", server.url, "--seconds", 0.3, "--json")
    assert r.exit_code == 0, r.output
    flat = " ".join(r.stdout.split())
    assert "missing: 'platform' ([mocap] platform_body of" in flat
    assert "Wand" in flat and "untracked" in flat
    obj = json.loads(rj.stdout)
    assert obj["missing"] == ["platform"]
    assert {b["name"]: b["state"] for b in obj["bodies"]} == {
        "base": "tracked",
        "Wand": "untracked",
    }


def test_streamed_but_never_tracked_rig_body_is_said(tmp_path):
    with NatNetServer(
        lambda: [
            BodyPose("base", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
            BodyPose("platform", 2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), False),
        ],
        bodies=[(1, "base"), (2, "platform")],
    ) as server:
        r = run("mocap", "bodies", "--mocap", server.url, "--seconds", 0.3)
    assert r.exit_code == 0, r.output
    assert "not tracked: 'platform'" in " ".join(r.stdout.split())


def test_simulated_rig_source(tmp_path):
    r = run("mocap", "bodies", "--mocap", "sim", "--seconds", 2, "--seed", 3, "--json")
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert obj["frames"] == pytest.approx(2 * 120, abs=2)  # the twin's 120 Hz, virtual time
    assert obj["rate_hz"] == pytest.approx(120.0, rel=0.01)
    got = {b["name"]: b for b in obj["bodies"]}
    assert got["base"]["id"] == 1 and got["platform"]["id"] == 2
    assert got["platform"]["role"] == "platform" and got["platform"]["fraction_tracked"] > 0.9
    assert obj["missing"] == []
    # the rig names the bodies: a rig.toml that renames them, the sim streams those names
    rig = (Path(__file__).resolve().parents[2] / "configs" / "rig.toml").read_text()
    cfg = tmp_path / "rig.toml"
    cfg.write_text(rig.replace('platform_body = "platform"', 'platform_body = "top"'))
    assert 'platform_body = "top"' in cfg.read_text()
    r = run("mocap", "bodies", "--mocap", "sim", "--config", cfg, "--seconds", 0.2, "--json")
    assert r.exit_code == 0, r.output
    assert [b["name"] for b in json.loads(r.stdout)["bodies"]] == ["base", "top"]
    r = run("mocap", "bodies", "--mocap", "sim", "--seconds", 0.2)
    assert "are both streamed" in " ".join(r.stdout.split())


def test_simulated_rig_served_over_natnet():
    """The twin's frames through the NatNet emulator (what `hsa sim serve` does): the real
    client lists the twin's bodies with the ids and names the frames carry."""
    from hsa_cli.model import load_rig
    from hsa_cli.sim.rig import SimRig

    sim = SimRig(load_rig(None))

    def latest():
        got = sim.mocap.poll(1 / 120)
        return got[-1] if got else None

    try:
        with NatNetServer(latest, bodies=[(1, "base"), (2, "platform")]) as server:
            r = run("mocap", "bodies", "--mocap", server.url, "--seconds", 0.3, "--json")
    finally:
        sim.close()
    assert r.exit_code == 0, r.output
    obj = json.loads(r.stdout)
    assert [(b["name"], b["id"], b["role"]) for b in obj["bodies"]] == [
        ("base", 1, "base"),
        ("platform", 2, "platform"),
    ]
    assert obj["frames"] > 5 and obj["missing"] == []
    assert all(b["fraction_tracked"] > 0.5 for b in obj["bodies"])


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--mocap", "udp://1.2.3.4"], "expected natnet://"),
        (["--mocap", "natnet://"], "natnet://"),
        (["--mocap", "natnet://127.0.0.1?rate=5"], "unknown option 'rate'"),
        (["--mocap", "sim", "--seconds", "0"], "--seconds 0: expected a duration > 0"),
        (["--mocap", "sim", "--seconds", "nan"], "--seconds nan"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, match):
    r = run("mocap", "bodies", *args)
    assert r.exit_code == 2, r.output
    assert match in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "Traceback" not in r.output


def test_no_server_is_one_line_exit_1():
    port = _free_port()  # nobody answers there
    url = f"natnet://127.0.0.1?mode=unicast&local=127.0.0.1&command_port={port}"
    r = run("mocap", "bodies", "--mocap", url, "--seconds", 0.1)
    assert r.exit_code == 1, r.output
    assert r.stderr.startswith("error: ") and len(r.stderr.strip().splitlines()) == 1


def test_sources_describe_their_bodies():
    from hsa_cli.model import load_rig
    from hsa_cli.sim.rig import SimRig

    sim = SimRig(load_rig(None))
    try:
        assert isinstance(sim.mocap, DescribedMocapSource)
        assert [(d.name, d.body_id) for d in sim.mocap.body_descriptions()] == [
            ("base", 1),
            ("platform", 2),
        ]
    finally:
        sim.close()
    with (
        NatNetServer(Feed(), bodies=[(4, "base")]) as server,
        NatNetClient.from_url(server.url) as client,
    ):
        assert isinstance(client, DescribedMocapSource)
        assert client.body_descriptions() == [BodyDescription("base", 4, -1, 3)]


@pytest.mark.skipif(not CAPTURES.is_dir(), reason="../shared/natnet-captures absent")
def test_survey_of_real_motive_packets():
    """Motive 2.1's own MODELDEF (one body "RaceQuad", id 2, 5 markers), a frame of it, then
    a frame of another session holding only body id 7 (not in that MODELDEF: named as the
    client names it, body_7)."""
    v = (3, 0)
    model = P.parse_message((CAPTURES / "modeldef_packet_v3.bin").read_bytes(), v).body
    frames = [
        P.parse_message((CAPTURES / name).read_bytes(), v).body
        for name in ("mocapframe_packet_v3.bin", "mocapframe_packet_occluded_v3.bin")
    ]
    survey = BodySurvey(
        BodyDescription(rb.name, rb.body_id, rb.parent_id, len(rb.marker_offsets_m))
        for rb in model.rigid_bodies
    )
    names = model.body_names_by_id()
    for f in frames:
        poses = [
            BodyPose(
                names.get(rb.body_id, f"body_{rb.body_id}"),
                rb.body_id,
                rb.position_m,
                rb.quat_xyzw,
                rb.tracking_valid,
                rb.mean_error_m,
            )
            for rb in f.rigid_bodies
        ]
        survey.add(MocapFrame(f.frame_number, f.timestamp_s, 0.0, {p.name: p for p in poses}))
    quad, other = survey.statuses({"RaceQuad": "platform"})
    assert (quad.name, quad.body_id, quad.markers, quad.described) == ("RaceQuad", 2, 5, True)
    assert quad.state == "lost" and quad.fraction_tracked == 0.5 and quad.role == "platform"
    assert quad.position_mm == pytest.approx([174.4466, 1447.1314, -734.3040], abs=1e-3)
    assert quad.mean_error_mm == pytest.approx(0.5152203, abs=1e-6)
    assert (other.name, other.body_id, other.described, other.markers) == ("body_7", 7, False, None)
    assert other.state == "tracked" and other.fraction_tracked == 0.5
    assert survey.missing(["base", "RaceQuad"]) == ["base"]


def test_table_keeps_names_and_numbers_whole_in_80_columns():
    """The text table on an 80-column terminal (CliRunner's width), markers column
    included: no number folds over two lines (a folded '-299.' over '8' reads as another
    value) and the body names stay whole; the role column only when a role is not the
    body's name."""
    bodies = [(1, "base"), (2, "platform")]
    with NatNetServer(Feed(), bodies=bodies, rate_hz=200.0) as server:
        r = run("mocap", "bodies", "--mocap", server.url, "--seconds", 0.3)
    assert r.exit_code == 0, r.output
    rows = {ln.split("│")[1].strip(): ln for ln in r.stdout.splitlines() if ln.count("│") > 5}
    assert set(rows) == {"base", "platform"}, r.stdout
    for line in rows.values():
        cells = [c.strip() for c in line.split("│")[2:-1]]
        # id, state, tracked %, err mm, x, y, z mm, markers: each whole on its line
        assert len(cells) == 8, line
        for c in cells[2:7]:
            float(c)
        int(cells[7])
    assert max(len(ln) for ln in r.stdout.splitlines()) <= 80
    assert " role " not in r.stdout
