"""NatNet packet builder/parser: real Motive captures, round trips for every version, fuzz."""

from __future__ import annotations

import contextlib
import importlib.util
import random
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hsa_cli.errors import MocapError
from hsa_cli.hardware import natnet_packets as P

CAPTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "natnet-captures"
needs_captures = pytest.mark.skipif(
    not CAPTURES.is_dir(), reason="../shared/natnet-captures absent"
)
V30 = (3, 0)


def _capture(name: str) -> bytes:
    return (CAPTURES / name).read_bytes()


# --------------------------------------------------------------------------- real captures


@needs_captures
def test_serverinfo_capture_decodes_to_motive_2_1():
    msg = P.parse_message(_capture("serverinfo_packet_v3.bin"), V30)
    assert msg.message_id == P.NAT_SERVERINFO
    info = msg.body
    assert info.app_name == "Motive"
    assert info.app_version == (2, 1, 0, 0)
    assert info.natnet_version == (3, 0, 0, 0)
    assert info.clock_freq_hz == 3312787
    assert info.data_port == 1511
    assert info.multicast is True
    assert info.multicast_group == "239.255.42.99"


@needs_captures
def test_connect_capture_is_natnetlib_3():
    msg = P.parse_message(_capture("connect_packet_v3.bin"), V30)
    assert msg.message_id == P.NAT_CONNECT
    assert msg.body == P.ConnectRequest("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0))
    # Our own CONNECT has the same 264-byte sSender layout as NatNetLib's.
    ours = P.build_connect(P.ConnectRequest("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0)))
    assert ours == _capture("connect_packet_v3.bin")


@needs_captures
def test_modeldef_capture_has_racequad_id_2_with_5_markers():
    model = P.parse_message(_capture("modeldef_packet_v3.bin"), V30).body
    assert model.body_names_by_id() == {2: "RaceQuad"}
    rb = model.rigid_bodies[0]
    assert rb.parent_id == -1
    assert rb.offset_m == (0.0, 0.0, 0.0)
    assert len(rb.marker_offsets_m) == 5
    assert rb.marker_offsets_m[0] == pytest.approx((0.16116, 0.035052, -0.032181), abs=1e-5)
    assert [ms.name for ms in model.marker_sets] == ["RaceQuad", "all"]
    assert model.marker_sets[1].marker_names == [f"RaceQuad_{i}" for i in range(1, 6)]
    # Rebuilding (datasets in our order) parses back to the same model.
    assert P.parse_modeldef(P.split_packet(P.build_modeldef(model, V30))[1], V30) == model


@needs_captures
def test_frame_capture_matches_motive_sample_client():
    raw = _capture("mocapframe_packet_v3.bin")
    frame = P.parse_message(raw, V30).body
    assert frame.frame_number == 162734
    assert frame.timestamp_s == pytest.approx(1356.12, abs=0.005)
    assert len(frame.rigid_bodies) == 1
    rb = frame.rigid_bodies[0]
    assert rb.body_id == 2
    assert rb.position_m == pytest.approx((0.1744466, 1.4471314, -0.7343040), abs=1e-6)
    assert rb.quat_xyzw == pytest.approx((-0.05459423, 0.5099482, 0.04370357, -0.8573577), abs=1e-6)
    assert rb.tracking_valid
    assert rb.mean_error_m == pytest.approx(0.0005152203)
    assert len(frame.marker_sets) == 0
    assert len(frame.unlabeled_markers_m) == 5
    assert len(frame.labeled_markers) == 6
    assert frame.labeled_markers[0].marker_id >> 16 == 2  # model id of RaceQuad
    assert frame.stamp_camera_mid_exposure == 1416497730518
    assert frame.stamp_data_received == 1416497745808
    assert frame.stamp_transmit == 1416497748722
    assert not frame.is_recording and not frame.tracked_models_changed
    # Our builder reproduces Motive's bytes exactly, end-of-data tag included.
    assert P.build_frame(frame, V30) == raw


@needs_captures
def test_occluded_frame_capture():
    raw = _capture("mocapframe_packet_occluded_v3.bin")
    frame = P.parse_message(raw, V30).body
    assert frame.frame_number == 269007
    assert [ms.name for ms in frame.marker_sets] == ["FakeTree", "all"]
    assert len(frame.rigid_bodies) == 1
    occluded = [m for m in frame.labeled_markers if m.params & 0x01]
    assert len(occluded) == 1
    assert P.build_frame(frame, V30) == raw


@needs_captures
def test_v3_frame_is_not_silently_read_as_4_1():
    raw = _capture("mocapframe_packet_v3.bin")
    with pytest.raises(P.NatNetParseError):
        P.parse_message(raw, (4, 1))


@needs_captures
@pytest.mark.parametrize(
    "name",
    [
        "serverinfo_packet_v3.bin",
        "modeldef_packet_v3.bin",
        "mocapframe_packet_v3.bin",
        "mocapframe_packet_occluded_v3.bin",
    ],
)
def test_every_truncation_of_a_capture_raises_parse_error_only(name):
    raw = _capture(name)
    msg_id = P.peek_message_id(raw)
    for cut in range(len(raw)):
        with pytest.raises(P.NatNetParseError):
            P.parse_message(raw[:cut], V30)
        # Truncated body with a header rewritten to match: the body parser must catch it.
        body = raw[4:cut] if cut > 4 else b""
        if msg_id == P.NAT_FRAMEOFDATA and len(body) < len(raw) - 8:
            with pytest.raises(P.NatNetParseError):
                P.parse_message(P.build_packet(msg_id, body), V30)


# --------------------------------------------------------------------------- round trips


def _rich_frame(v: tuple[int, int]) -> P.FrameOfData:
    # Values exact in float32 so that equality after the round trip is exact.
    rb = P.RigidBodyData(3, (0.125, -0.5, 1.25), (0.0, 0.0, 0.5, 0.75), 2.0**-12, 1)
    lm = P.LabeledMarker((3 << 16) | 1, (0.5, 0.25, 0.125), 2.0**-6, 10, 2.0**-11)
    return P.FrameOfData(
        frame_number=1234,
        rigid_bodies=[rb, P.RigidBodyData(4, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 0)],
        marker_sets=[P.MarkerSetData("base", [(1.0, 2.0, 3.0)]), P.MarkerSetData("all", [])],
        unlabeled_markers_m=[(0.5, 0.5, 0.5)],
        skeletons=[P.SkeletonData(9, [rb])],
        assets=[P.AssetData(11, [rb], [lm])] if v >= (4, 1) else [],
        labeled_markers=[lm, lm],
        force_plates=[P.AnalogData(1, [[1.0, 2.0], [3.0]])],
        devices=[P.AnalogData(2, [[0.5]])],
        timecode=7,
        timecode_sub=8,
        timestamp_s=12.345678901,
        stamp_camera_mid_exposure=2**40 + 1,
        stamp_data_received=2**40 + 2,
        stamp_transmit=2**40 + 3,
        precision_timestamp_s=1_700_000_000 if v >= (4, 1) else 0,
        precision_timestamp_frac=123456 if v >= (4, 1) else 0,
        params=P.FRAME_PARAM_MODELS_CHANGED,
    )


@pytest.mark.parametrize("v", P.SUPPORTED_VERSIONS)
def test_frame_round_trip_every_version(v):
    frame = _rich_frame(v)
    assert P.parse_message(P.build_frame(frame, v), v).body == frame


def test_versions_differ_on_the_wire():
    sizes = {v: len(P.build_frame(_rich_frame(v), v)) for v in P.SUPPORTED_VERSIONS}
    assert sizes[(3, 0)] == sizes[(3, 1)] == sizes[(4, 0)]
    assert sizes[(4, 1)] == sizes[(4, 2)] > sizes[(4, 0)]  # sizes, assets, precision time


@pytest.mark.parametrize("v", P.SUPPORTED_VERSIONS)
def test_modeldef_round_trip_every_version(v):
    rb = P.RigidBodyDescription(
        "platform",
        2,
        -1,
        (0.0, 0.0625, 0.0),
        (0.0, 0.0, 0.5, 0.75) if v >= (4, 2) else (0.0, 0.0, 0.0, 1.0),
        [(0.03125, 0.0, 0.0), (0.0, -0.03125, 0.0)],
        [0, 0],
        ["platform_1", "platform_2"] if v >= (4, 0) else [],
    )
    model = P.ModelDef(
        marker_sets=[P.MarkerSetDescription("platform", ["m1", "m2"])],
        rigid_bodies=[P.RigidBodyDescription("base", 1), rb],
        skeletons=[P.SkeletonDescription("skel", 5, [P.RigidBodyDescription("bone", 6, 5)])],
        cameras=[P.CameraDescription("Prime 13 #1", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))],
        other=[
            (P.DS_FORCE_PLATE, P.force_plate_description_bytes(1, "FP-1", ["Fx", "Fy"])),
            (P.DS_DEVICE, P.device_description_bytes(2, "NI-DAQ", "SN2", ["ai0"])),
        ],
    )
    parsed = P.parse_message(P.build_modeldef(model, v), v).body
    assert parsed == model
    assert parsed.body_names_by_id() == {1: "base", 2: "platform"}


def test_4_0_frame_with_precision_timestamp_is_read_either_way():
    # Some SDK samples read the precision timestamp from 4.0 on, others from 4.1.
    frame = _rich_frame((4, 1))
    frame.assets = []
    with_prec = P.build_frame(frame, (4, 1))
    # Rebuild as 4.0 (no sizes, no assets) and insert the 8 precision bytes before params.
    plain = bytearray(P.build_frame(frame, (4, 0)))
    prec = struct.pack("<II", frame.precision_timestamp_s, frame.precision_timestamp_frac)
    body = bytes(plain[4:-6]) + prec + bytes(plain[-6:])
    parsed = P.parse_message(P.build_packet(P.NAT_FRAMEOFDATA, body), (4, 0)).body
    assert parsed == frame
    assert len(with_prec) > len(plain)
    frame.precision_timestamp_s = frame.precision_timestamp_frac = 0
    assert P.parse_message(P.build_frame(frame, (4, 0)), (4, 0)).body == frame


def test_modeldef_4_1_skips_unknown_dataset_by_size_but_3_0_refuses():
    model = P.ModelDef(
        rigid_bodies=[P.RigidBodyDescription("base", 1)], other=[(42, b"\x01\x02\x03")]
    )
    assert P.parse_message(P.build_modeldef(model, (4, 1)), (4, 1)).body == model
    with pytest.raises(P.NatNetParseError, match="unknown MODELDEF dataset type 42"):
        P.parse_message(P.build_modeldef(model, (3, 0)), (3, 0))


def test_4_1_section_that_does_not_decode_is_skipped_by_its_size():
    v = (4, 1)
    frame = _rich_frame(v)
    raw = bytearray(P.build_frame(frame, v))
    # Find the labeled-marker section header (count 2, size 52) and corrupt its body.
    hdr = struct.pack("<ii", 2, 2 * 26)
    at = bytes(raw).index(hdr, 4)
    raw[at + 8 + 4 : at + 8 + 8] = b"\xff\xff\xff\xff"  # a NaN x; still decodes...
    raw[at] = 3  # ...but count 3 cannot fit 52 bytes: skipped, not fatal
    parsed = P.parse_message(bytes(raw), v).body
    assert parsed.skipped_sections == ["labeled markers"]
    assert parsed.labeled_markers == []
    assert parsed.rigid_bodies == frame.rigid_bodies
    assert parsed.force_plates == frame.force_plates  # the sections after it still decode
    assert parsed.timestamp_s == frame.timestamp_s


def test_rigid_body_section_that_does_not_fit_is_an_error():
    v = (4, 1)
    raw = bytearray(P.build_frame(_rich_frame(v), v))
    hdr = struct.pack("<ii", 2, 2 * 38)
    at = bytes(raw).index(hdr, 4)
    raw[at] = 5
    with pytest.raises(P.NatNetParseError, match="rigid bodies"):
        P.parse_message(bytes(raw), v)


def test_small_messages_round_trip():
    assert P.parse_message(P.build_keepalive()).message_id == P.NAT_KEEPALIVE
    assert P.parse_message(P.build_request_modeldef()).body == b""
    assert P.parse_message(P.build_request("TimelinePlay")).body == "TimelinePlay"
    assert P.parse_message(P.build_response(0)).body == 0
    assert P.parse_message(P.build_response("Bitstream,4.1")).body == "Bitstream,4.1"
    assert P.parse_message(P.build_message_string("hello")).body == "hello"
    info = P.ServerInfo(
        "Motive", (3, 1, 0, 0), (4, 2, 0, 0), 10_000_000, 1511, False, "239.255.42.99"
    )
    assert P.parse_message(P.build_serverinfo(info)).body == info


def test_sdk_python_connect_form_is_understood():
    payload = bytearray(271)
    payload[0:4] = b"Ping"
    payload[265:269] = bytes((4, 2, 0, 0))
    req = P.parse_message(P.build_packet(P.NAT_CONNECT, bytes(payload))).body
    assert req.app_name == "Ping" and req.natnet_version == (4, 2, 0, 0)


def test_unsupported_version_and_bad_header():
    with pytest.raises(P.NatNetParseError, match="not supported"):
        P.parse_frame(b"", (2, 9))
    with pytest.raises(P.NatNetParseError, match="length field"):
        P.parse_message(b"\x07\x00\x10\x00abc")
    assert issubclass(P.NatNetParseError, MocapError)


# --------------------------------------------------------------------------- hypothesis

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(f32, f32, f32)
quat = st.tuples(f32, f32, f32, f32)
i32 = st.integers(-(2**31), 2**31 - 1)
i16 = st.integers(-(2**15), 2**15 - 1)
u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
names = st.text(st.characters(blacklist_characters="\0", blacklist_categories=("Cs",)), max_size=10)
small = {"max_size": 3}
rbs = st.builds(P.RigidBodyData, i32, vec3, quat, f32, i16)
lms = st.builds(P.LabeledMarker, i32, vec3, f32, i16, f32)
analog = st.builds(P.AnalogData, i32, st.lists(st.lists(f32, **small), **small))


@st.composite
def frames(draw, v):
    new = v >= (4, 1)
    return P.FrameOfData(
        frame_number=draw(i32),
        rigid_bodies=draw(st.lists(rbs, max_size=5)),
        marker_sets=draw(
            st.lists(st.builds(P.MarkerSetData, names, st.lists(vec3, **small)), **small)
        ),
        unlabeled_markers_m=draw(st.lists(vec3, **small)),
        skeletons=draw(st.lists(st.builds(P.SkeletonData, i32, st.lists(rbs, **small)), **small)),
        assets=draw(
            st.lists(
                st.builds(P.AssetData, i32, st.lists(rbs, **small), st.lists(lms, **small)), **small
            )
        )
        if new
        else [],
        labeled_markers=draw(st.lists(lms, **small)),
        force_plates=draw(st.lists(analog, **small)),
        devices=draw(st.lists(analog, **small)),
        timecode=draw(u32),
        timecode_sub=draw(u32),
        timestamp_s=draw(st.floats(allow_nan=False)),
        stamp_camera_mid_exposure=draw(u64),
        stamp_data_received=draw(u64),
        stamp_transmit=draw(u64),
        precision_timestamp_s=draw(u32) if new else 0,
        precision_timestamp_frac=draw(u32) if new else 0,
        params=draw(i16),
    )


@pytest.mark.parametrize("v", P.SUPPORTED_VERSIONS)
@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_property_frame_round_trip(v, data):
    frame = data.draw(frames(v))
    assert P.parse_message(P.build_frame(frame, v), v).body == frame


rb_descs = st.builds(
    P.RigidBodyDescription,
    names,
    i32,
    i32,
    vec3,
    st.just((0.0, 0.0, 0.0, 1.0)),
    st.just([]),
    st.just([]),
    st.just([]),
)


@pytest.mark.parametrize("v", P.SUPPORTED_VERSIONS)
@settings(max_examples=20, deadline=None)
@given(
    bodies=st.lists(rb_descs, max_size=6),
    sets=st.lists(st.builds(P.MarkerSetDescription, names, st.lists(names, **small)), **small),
)
def test_property_modeldef_round_trip(v, bodies, sets):
    model = P.ModelDef(marker_sets=sets, rigid_bodies=bodies)
    assert P.parse_message(P.build_modeldef(model, v), v).body == model


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=400), v=st.sampled_from(P.SUPPORTED_VERSIONS))
def test_property_random_bytes_raise_only_parse_error(data, v):
    with contextlib.suppress(P.NatNetParseError):
        P.parse_message(data, v)
    # Also as a body behind a matching header, for the two version-dependent messages.
    for msg_id in (P.NAT_FRAMEOFDATA, P.NAT_MODELDEF):
        with contextlib.suppress(P.NatNetParseError):
            P.parse_message(P.build_packet(msg_id, data), v)


@settings(max_examples=50, deadline=None)
@given(data=st.data(), v=st.sampled_from(P.SUPPORTED_VERSIONS))
def test_property_mutated_valid_frames_raise_only_parse_error(data, v):
    raw = bytearray(P.build_frame(data.draw(frames(v)), v))
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    with contextlib.suppress(P.NatNetParseError):
        P.parse_message(bytes(raw), v)


# --------------------------------------------------------------------------- fuzz (small)


def _load_fuzz():
    path = Path(__file__).resolve().parents[2] / "bench" / "fuzz_natnet.py"
    spec = importlib.util.spec_from_file_location("fuzz_natnet", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fuzz_a_few_thousand_mutated_packets():
    fuzz = _load_fuzz()
    counts = fuzz.run_fuzz(3000, rng=random.Random(7))
    assert counts["crashes"] == 0
    assert counts["packets"] == 3000
    assert counts["parse_errors"] > 0 and counts["parsed"] > 0  # both paths exercised
