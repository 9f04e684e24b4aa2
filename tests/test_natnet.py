"""protocol.natnet: real Motive vectors, hand-packed layouts, round trips and every bad input."""

import math
import struct
import tracemalloc

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import natnet as nn
from tests.vectors import natnet_vector as vector

VECTOR_NAMES = [
    "serverinfo.bin",
    "mocapframe.bin",
    "mocapframe_occluded.bin",
    "modeldef.bin",
    "connect.bin",
    "discovery.bin",
    "echorequest.bin",
    "echoresponse.bin",
    "requestmodeldef.bin",
]
V30, V31, V40, V41, V42 = (3, 0), (3, 1), (4, 0), (4, 1), (4, 2)
FRAME_VERSIONS = [V30, V31, V40, V41]


def f32(x: float) -> float:
    """x rounded to float32, as NatNet carries it."""
    rounded: float = struct.unpack("<f", struct.pack("<f", x))[0]
    return rounded


def close(actual: tuple[float, ...], expected: tuple[float, ...]) -> bool:
    """Equal to the README's values, which are printed to about 7 significant digits."""
    return actual == pytest.approx(expected, rel=1e-6, abs=1e-9)


def with_length(datagram: bytes) -> bytes:
    """The datagram with its header's payload length fixed to match what it carries."""
    return datagram[:2] + struct.pack("<H", len(datagram) - 4) + datagram[4:]


def patched(datagram: bytes, offset: int, fmt: str, *values: object) -> bytes:
    """The datagram with ``values`` packed over the bytes at ``offset``."""
    out = bytearray(datagram)
    struct.pack_into(fmt, out, offset, *values)
    return bytes(out)


def decode_error(datagram: bytes, version: nn.Version = V30) -> nn.DecodeError:
    """Decode a datagram that must fail, returning the DecodeError."""
    with pytest.raises(nn.DecodeError) as info:
        nn.decode(datagram, version)
    return info.value


def assert_names(err: nn.DecodeError, message_type: str, field: str, offset: int) -> None:
    """The error's message names the message type, the field and the byte offset."""
    assert (err.message_type, err.field, err.offset) == (message_type, field, offset)
    text = str(err)
    assert message_type in text
    assert field in text
    assert f"offset {offset}" in text


# ---------------------------------------------------------------------------------------------
# Hand-packed layouts (PacketClient.cpp / NatNetClient.py, written out independently)
# ---------------------------------------------------------------------------------------------


def rb_record(
    rid: int, pos: tuple[float, ...], xyzw: tuple[float, ...], err: float, params: int
) -> bytes:
    """One rigid-body record as NatNet sends it: id, x y z, qx qy qz qw, mean error, params."""
    return struct.pack("<i3f4ffh", rid, *pos, *xyzw, err, params)


def lm_record(mid: int, pos: tuple[float, ...], size: float, params: int, residual: float) -> bytes:
    """One labeled-marker record: id, x y z, size, params, residual."""
    return struct.pack("<I3ffhf", mid, *pos, size, params, residual)


def section41(count: int, body: bytes) -> bytes:
    """A NatNet 4.1 frame section: count, byte count, body."""
    return struct.pack("<ii", count, len(body)) + body


def hand_frame_41() -> bytes:
    """A NatNet 4.1 FRAMEOFDATA with every section populated, packed field by field."""
    payload = struct.pack("<i", 4242)
    payload += section41(1, b"hand\0" + struct.pack("<i3f", 1, 1.0, 2.0, 3.0))
    payload += section41(1, struct.pack("<3f", 4.0, 5.0, 6.0))
    payload += section41(1, rb_record(7, (0.5, 1.5, -2.5), (0.0, 0.0, 0.6, 0.8), 0.001, 1))
    payload += section41(1, struct.pack("<ii", 3, 1) + rb_record(30, (1, 2, 3), (0, 0, 0, 1), 0, 0))
    asset = struct.pack("<ii", 9, 1) + rb_record(90, (9, 8, 7), (1, 0, 0, 0), 0.25, 1)
    asset += struct.pack("<i", 1) + lm_record(0x00090001, (6, 5, 4), 0.015, 2, 0.5)
    payload += section41(1, asset)
    payload += section41(2, lm_record(0x00070003, (0.25, 0.5, 0.75), 0.02, 10, 0.125) * 2)
    plate = struct.pack("<ii", 5, 2) + struct.pack("<i2f", 2, 1.0, 2.0) + struct.pack("<i", 0)
    payload += section41(1, plate)
    payload += section41(1, struct.pack("<ii", 6, 1) + struct.pack("<if", 1, -1.0))
    # timecode, subframe, timestamp, three stamps, precision secs/fraction, params, end tag
    payload += struct.pack("<IIdQQQIIhi", 0x01020304, 5, 99.5, 1000, 2000, 3000, 77, 88, 2, 0)
    return struct.pack("<HH", 7, len(payload)) + payload


def rb_description(
    name: bytes, rid: int, version: nn.Version, markers: int = 2, orientation: bool = False
) -> bytes:
    """A rigid-body description: name, id, parent -1, offset, (4.2 quaternion), markers."""
    out = name + b"\0" + struct.pack("<ii3f", rid, -1, 0.5, 0.25, 0.125)
    if orientation:
        out += struct.pack("<4f", 0.0, 0.0, 0.6, 0.8)
    out += struct.pack("<i", markers)
    out += b"".join(struct.pack("<3f", i, -i, 2 * i) for i in range(markers))
    out += b"".join(struct.pack("<i", 100 + i) for i in range(markers))
    if version >= V40:
        out += b"".join(b"M%d\0" % i for i in range(markers))
    return out


def other_datasets(version: nn.Version) -> list[tuple[int, bytes]]:
    """Marker-set, skeleton, force-plate, device and camera descriptions, as (type, body)."""
    marker_set = b"set\0" + struct.pack("<i", 2) + b"a\0b\0"
    skeleton = b"skel\0" + struct.pack("<ii", 4, 1) + rb_description(b"bone", 41, version)
    plate = struct.pack("<i", 3) + b"SN-1\0" + struct.pack("<161f", *range(161))
    plate += struct.pack("<iii", 1, 2, 2) + b"Fx\0Fy\0"
    device = struct.pack("<i", 8) + b"dev\0SN-2\0" + struct.pack("<iii", 1, 2, 1) + b"ch\0"
    camera = b"cam\0" + struct.pack("<7f", 1, 2, 3, 0, 0, 0, 1)
    return [(0, marker_set), (2, skeleton), (3, plate), (4, device), (5, camera)]


def modeldef(datasets: list[tuple[int, bytes]], version: nn.Version) -> bytes:
    """A MODELDEF datagram: dataset count, then type (and from 4.1 byte count) and body each."""
    payload = struct.pack("<i", len(datasets))
    for kind, body in datasets:
        payload += struct.pack("<i", kind)
        if version >= V41:
            payload += struct.pack("<i", len(body))
        payload += body
    return struct.pack("<HH", 5, len(payload)) + payload


EXPECTED_MARKERS = tuple(
    nn.RigidBodyMarker((float(i), float(-i), float(2 * i)), 100 + i) for i in range(2)
)


def expected_description(
    version: nn.Version, orientation: nn.Quat = nn.IDENTITY
) -> nn.RigidBodyDescription:
    """What rb_description(b"body", 12, version) decodes to."""
    markers = EXPECTED_MARKERS
    if version >= V40:
        markers = tuple(
            nn.RigidBodyMarker(m.position, m.active_label, f"M{i}") for i, m in enumerate(markers)
        )
    return nn.RigidBodyDescription("body", 12, -1, (0.5, 0.25, 0.125), orientation, markers)


# ---------------------------------------------------------------------------------------------
# The captured Motive 2.1 / NatNet 3.0 vectors, against their README
# ---------------------------------------------------------------------------------------------


def test_serverinfo_vector() -> None:
    info = nn.decode(vector("serverinfo.bin"), V30)
    assert info == nn.ServerInfo(
        "Motive", (2, 1, 0, 0), (3, 0, 0, 0), 3_312_787, 1511, True, "239.255.42.99"
    )
    assert info.version == V30
    assert nn.version_from_bytes(info.natnet_version) == (3, 0)


def test_mocapframe_vector() -> None:
    frame = nn.decode(vector("mocapframe.bin"), V30)
    assert isinstance(frame, nn.FrameOfData)
    assert frame.frame_number == 162734
    assert frame.marker_sets == ()
    assert len(frame.legacy_markers) == 5
    (body,) = frame.rigid_bodies
    assert body.id == 2
    assert close(body.position, (0.1744466, 1.4471314, -0.7343040))
    # README gives (qx, qy, qz, qw); the decoder returns (w, x, y, z)
    assert close(body.orientation, (-0.8573577, -0.05459423, 0.5099482, 0.04370357))
    assert close((body.mean_error,), (0.0005152203,))
    assert body.params == 1
    assert body.tracking_valid
    assert frame.skeletons == ()
    assert frame.assets == ()
    assert len(frame.labeled_markers) == 6
    first, last = frame.labeled_markers[0], frame.labeled_markers[-1]
    assert (first.model_id, first.marker_id, first.id) == (2, 1, 2 << 16 | 1)
    assert close(first.position, (0.1272162, 1.5050275, -0.8858284))
    assert close((first.size, first.residual), (0.02143982, 0.0002074828))
    assert first.params == 10
    assert (last.model_id, last.marker_id) == (0, 50007)
    assert close(last.position, (0.1708117, 1.5076591, -0.8402346))
    assert close((last.size, last.residual), (0.02015734, 0.0005593782))
    assert last.params == 18
    assert frame.force_plates == ()
    assert frame.devices == ()
    assert (frame.timecode, frame.timecode_subframe) == (0, 0)
    assert frame.timestamp == pytest.approx(1356.1167, abs=5e-5)
    assert frame.stamp_camera_mid_exposure == 1416497730518
    assert frame.stamp_data_received == 1416497745808
    assert frame.stamp_transmit == 1416497748722
    clock = 3_312_787
    latency_ms = (frame.stamp_transmit - frame.stamp_camera_mid_exposure) / clock * 1e3
    assert round(latency_ms, 2) == 5.50
    assert round((frame.stamp_transmit - frame.stamp_data_received) / clock * 1e3, 2) == 0.88
    assert (frame.precision_timestamp_secs, frame.precision_timestamp_frac_secs) == (0, 0)
    assert frame.params == 0


def test_occluded_frame_vector() -> None:
    data = vector("mocapframe_occluded.bin")
    assert len(data) == 365
    frame = nn.decode(data, V30)
    assert isinstance(frame, nn.FrameOfData)
    # read off the hex dump: frame 0x00041acf, sets "FakeTree" and "all" of 5 markers each,
    # rigid body 7, labeled markers 2..5 of model 7 (marker 1 is missing: occluded)
    assert frame.frame_number == 0x00041ACF
    assert [(s.name, len(s.markers)) for s in frame.marker_sets] == [("FakeTree", 5), ("all", 5)]
    assert [b.id for b in frame.rigid_bodies] == [7]
    assert [(m.model_id, m.marker_id) for m in frame.labeled_markers] == [
        (7, i) for i in (2, 3, 4, 5)
    ]
    assert any(m.occluded for m in frame.labeled_markers)
    assert frame.marker_sets[0].markers[1] == frame.labeled_markers[0].position


def test_modeldef_vector() -> None:
    model = nn.decode(vector("modeldef.bin"), V30)
    assert isinstance(model, nn.ModelDef)
    # one rigid body (README); name, ids and marker count read off the hex dump; the two
    # marker-set datasets that follow it are skipped
    (body,) = model.rigid_bodies
    assert (body.name, body.id, body.parent_id, body.offset) == ("RaceQuad", 2, -1, (0, 0, 0))
    assert len(body.markers) == 5
    assert all(m.name == "" and m.active_label == 0 for m in body.markers)
    assert body.orientation == nn.IDENTITY


@pytest.mark.parametrize(
    ("name", "cls"), [("connect.bin", nn.Connect), ("discovery.bin", nn.Discovery)]
)
def test_client_hello_vectors(name: str, cls: type) -> None:
    assert nn.decode(vector(name), V30) == cls("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0))


def test_echo_and_request_modeldef_vectors() -> None:
    request = nn.decode(vector("echorequest.bin"), V30)
    response = nn.decode(vector("echoresponse.bin"), V30)
    assert request == nn.EchoRequest(0x109A664E)  # 8-byte client timestamp, from the hex dump
    assert response == nn.EchoResponse(request.client_timestamp, 0x149CDE48504)
    assert nn.decode(vector("requestmodeldef.bin"), V30) == nn.RequestModelDef()


@pytest.mark.parametrize(
    "name",
    [
        "mocapframe.bin",
        "mocapframe_occluded.bin",
        "connect.bin",
        "discovery.bin",
        "echorequest.bin",
        "echoresponse.bin",
        "requestmodeldef.bin",
    ],
)
def test_vectors_reencode_to_the_same_bytes(name: str) -> None:
    data = vector(name)
    assert nn.encode(nn.decode(data, V30), V30) == data


def test_serverinfo_reencodes_but_zero_fills_the_name_field() -> None:
    data = vector("serverinfo.bin")
    again = nn.encode(nn.decode(data, V30), V30)
    name_end = 4 + len(b"Motive\0")
    assert len(again) == len(data) == 283
    assert again[:name_end] == data[:name_end]
    assert again[name_end : 4 + 256] == bytes(256 - 7)
    assert again[4 + 256 :] == data[4 + 256 :]


# ---------------------------------------------------------------------------------------------
# NatNet 4.x layouts, hand-packed
# ---------------------------------------------------------------------------------------------


def test_hand_packed_41_frame_decodes_and_reencodes() -> None:
    data = hand_frame_41()
    frame = nn.decode(data, V41)
    assert frame == nn.FrameOfData(
        4242,
        marker_sets=(nn.MarkerSet("hand", ((1.0, 2.0, 3.0),)),),
        legacy_markers=((4.0, 5.0, 6.0),),
        rigid_bodies=(
            nn.RigidBody(7, (0.5, 1.5, -2.5), (f32(0.8), 0.0, 0.0, f32(0.6)), f32(0.001), 1),
        ),
        skeletons=(nn.Skeleton(3, (nn.RigidBody(30, (1, 2, 3), (1, 0, 0, 0), 0, 0),)),),
        assets=(
            nn.Asset(
                9,
                (nn.RigidBody(90, (9, 8, 7), (0, 1, 0, 0), 0.25, 1),),
                (nn.LabeledMarker(0x00090001, (6, 5, 4), f32(0.015), 2, 0.5),),
            ),
        ),
        labeled_markers=(nn.LabeledMarker(0x00070003, (0.25, 0.5, 0.75), f32(0.02), 10, 0.125),)
        * 2,
        force_plates=(nn.ForcePlate(5, ((1.0, 2.0), ())),),
        devices=(nn.Device(6, ((-1.0,),)),),
        timecode=0x01020304,
        timecode_subframe=5,
        timestamp=99.5,
        stamp_camera_mid_exposure=1000,
        stamp_data_received=2000,
        stamp_transmit=3000,
        precision_timestamp_secs=77,
        precision_timestamp_frac_secs=88,
        params=2,
    )
    assert nn.encode(frame, V41) == data


def test_40_frame_has_no_assets_or_precision_timestamp() -> None:
    payload = struct.pack("<iiii", 1, 0, 0, 1) + rb_record(3, (1, 2, 3), (0, 0, 0, 1), 0, 1)
    payload += struct.pack("<iiii", 0, 0, 0, 0) + struct.pack("<IIdQQQhi", 0, 0, 2.0, 1, 2, 3, 0, 0)
    data = struct.pack("<HH", 7, len(payload)) + payload
    frame = nn.decode(data, V40)
    assert frame == nn.FrameOfData(
        1,
        rigid_bodies=(nn.RigidBody(3, (1, 2, 3), (1, 0, 0, 0), 0, 1),),
        timestamp=2.0,
        stamp_camera_mid_exposure=1,
        stamp_data_received=2,
        stamp_transmit=3,
    )
    assert nn.encode(frame, V40) == data


@pytest.mark.parametrize("version", [V30, V40])
def test_modeldef_before_41_parses_other_datasets_to_skip_them(version: nn.Version) -> None:
    datasets = other_datasets(version)
    datasets.insert(2, (1, rb_description(b"body", 12, version)))
    model = nn.decode(modeldef(datasets, version), version)
    assert model == nn.ModelDef((expected_description(version),))


def test_modeldef_41_skips_other_datasets_by_their_byte_count() -> None:
    asset = b"asset\0" + struct.pack("<iii", 1, 2, 0) + struct.pack("<i", 0)
    datasets = [
        *other_datasets(V41),
        (6, asset),
        (42, b"from the future"),
        (1, rb_description(b"body", 12, V41)),
    ]
    model = nn.decode(modeldef(datasets, V41), V41)
    assert model == nn.ModelDef((expected_description(V41),))


def test_modeldef_42_carries_the_rigid_body_orientation() -> None:
    data = modeldef([(1, rb_description(b"body", 12, V42, orientation=True))], V42)
    model = nn.decode(data, V42)
    assert model == nn.ModelDef((expected_description(V42, (f32(0.8), 0.0, 0.0, f32(0.6))),))
    assert nn.encode(model, V42) == data


@pytest.mark.parametrize("version", [V30, V40, V41])
def test_modeldef_of_rigid_bodies_reencodes(version: nn.Version) -> None:
    data = modeldef([(1, rb_description(b"body", 12, version))], version)
    assert nn.encode(nn.decode(data, version), version) == data


def test_connect_is_laid_out_as_natnetclient_py_sends_it() -> None:
    # NatNetClient.py: 270 bytes, "Ping" at 0, version bytes at 265..268, then a NUL; size 271
    body = bytearray(270)
    body[0:4] = b"Ping"
    body[265:269] = bytes((4, 1, 0, 0))
    datagram = struct.pack("<HH", 0, 271) + bytes(body) + b"\0"
    connect = nn.Connect(app_name="Ping", requested_version=(4, 1, 0, 0))
    assert nn.encode(connect, V41) == datagram
    assert nn.decode(datagram, V41) == connect


def test_client_requests_encode_to_their_wire_bytes() -> None:
    assert nn.encode(nn.Request("Bitstream,4.1"), V41) == b"\x02\x00\x0e\x00Bitstream,4.1\x00"
    assert nn.encode(nn.KeepAlive(), V41) == b"\x0a\x00\x00\x00"
    assert nn.encode(nn.RequestModelDef(), V41) == b"\x04\x00\x00\x00"
    assert nn.encode(nn.EchoRequest(1), V41) == b"\x0c\x00\x08\x00" + (1).to_bytes(8, "little")
    assert nn.decode(b"\x02\x00\x0e\x00Bitstream,4.1\x00", V41) == nn.Request("Bitstream,4.1")
    assert nn.decode(b"\x0a\x00\x00\x00", V41) == nn.KeepAlive()


def test_serverinfo_before_natnet_3_has_no_connection_details() -> None:
    payload = b"Motive".ljust(256, b"\0") + bytes((1, 10, 0, 0, 2, 10, 0, 0))
    info = nn.decode(struct.pack("<HH", 1, 264) + payload, V30)
    assert info == nn.ServerInfo("Motive", (1, 10, 0, 0), (2, 10, 0, 0))
    assert info.version == (2, 10)


def test_decode_accepts_bytearray_and_memoryview() -> None:
    data = hand_frame_41()
    expected = nn.decode(data, V41)
    assert nn.decode(bytearray(data), V41) == expected
    assert nn.decode(memoryview(data), V41) == expected


def test_records_behave_as_an_immutable_tuple() -> None:
    frame = nn.decode(hand_frame_41(), V41)
    assert isinstance(frame, nn.FrameOfData)
    markers = frame.labeled_markers
    assert isinstance(markers, nn.Records)
    expected = (nn.LabeledMarker(0x00070003, (0.25, 0.5, 0.75), f32(0.02), 10, 0.125),) * 2
    assert markers == expected
    assert expected == markers
    assert markers != expected[:1]
    assert markers[1:] == expected[1:]
    assert list(markers) == list(expected)
    assert hash(markers) == hash(expected)
    assert repr(markers) == f"Records({expected!r})"
    assert markers != [*expected]


# ---------------------------------------------------------------------------------------------
# Round trips (hypothesis): values that survive float32 come back equal
# ---------------------------------------------------------------------------------------------

f32s = st.floats(width=32, allow_nan=False, allow_infinity=False)
vec3s = st.tuples(f32s, f32s, f32s)
quats = st.tuples(f32s, f32s, f32s, f32s)
i32s = st.integers(-(2**31), 2**31 - 1)
u16s = st.integers(0, 2**16 - 1)
u32s = st.integers(0, 2**32 - 1)
u64s = st.integers(0, 2**64 - 1)
names = st.text(st.characters(blacklist_characters="\0", blacklist_categories=["Cs"]), max_size=8)


def tuples_of(strategy: st.SearchStrategy, max_size: int = 3) -> st.SearchStrategy:
    """Short tuples of ``strategy``."""
    return st.lists(strategy, max_size=max_size).map(tuple)


rigid_bodies = st.builds(nn.RigidBody, i32s, vec3s, quats, f32s, u16s)
labeled_markers = st.builds(nn.LabeledMarker, u32s, vec3s, f32s, u16s, f32s)
channels = tuples_of(tuples_of(f32s, 4))


def frames(version: nn.Version) -> st.SearchStrategy:
    """FRAMEOFDATA values that the given version can carry."""
    has_41 = version >= V41
    return st.builds(
        nn.FrameOfData,
        frame_number=i32s,
        marker_sets=tuples_of(st.builds(nn.MarkerSet, names, tuples_of(vec3s))),
        legacy_markers=tuples_of(vec3s),
        rigid_bodies=tuples_of(rigid_bodies, 4),
        skeletons=tuples_of(st.builds(nn.Skeleton, i32s, tuples_of(rigid_bodies))),
        assets=tuples_of(
            st.builds(nn.Asset, i32s, tuples_of(rigid_bodies), tuples_of(labeled_markers))
        )
        if has_41
        else st.just(()),
        labeled_markers=tuples_of(labeled_markers, 6),
        force_plates=tuples_of(st.builds(nn.ForcePlate, i32s, channels)),
        devices=tuples_of(st.builds(nn.Device, i32s, channels)),
        timecode=u32s,
        timecode_subframe=u32s,
        timestamp=st.floats(allow_nan=False, allow_infinity=False),
        stamp_camera_mid_exposure=u64s,
        stamp_data_received=u64s,
        stamp_transmit=u64s,
        precision_timestamp_secs=u32s if has_41 else st.just(0),
        precision_timestamp_frac_secs=u32s if has_41 else st.just(0),
        params=u16s,
    )


@pytest.mark.fuzz
@pytest.mark.parametrize("version", FRAME_VERSIONS)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_frame_round_trip(version: nn.Version, data: st.DataObject) -> None:
    frame = data.draw(frames(version))
    assert nn.decode(nn.encode(frame, version), version) == frame


def descriptions(version: nn.Version) -> st.SearchStrategy:
    """Rigid-body descriptions the version can carry (names from 4.0, orientation from 4.2)."""
    marker_names = names if version >= V40 else st.just("")
    return st.builds(
        nn.RigidBodyDescription,
        names,
        i32s,
        i32s,
        vec3s,
        quats if version >= V42 else st.just(nn.IDENTITY),
        tuples_of(st.builds(nn.RigidBodyMarker, vec3s, i32s, marker_names)),
    )


@pytest.mark.fuzz
@pytest.mark.parametrize("version", [*FRAME_VERSIONS, V42])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_modeldef_round_trip(version: nn.Version, data: st.DataObject) -> None:
    model = nn.ModelDef(data.draw(tuples_of(descriptions(version))))
    assert nn.decode(nn.encode(model, version), version) == model


version_bytes = st.tuples(*[st.integers(0, 255)] * 4)
short_names = st.text(
    st.characters(blacklist_characters="\0", blacklist_categories=["Cs"]), max_size=60
)
messages = st.one_of(
    st.builds(
        nn.ServerInfo,
        short_names,
        version_bytes,
        st.tuples(st.integers(3, 255), *[st.integers(0, 255)] * 3),
        u64s,
        u16s,
        st.booleans(),
        st.ip_addresses(v=4).map(str),
    ),
    st.builds(
        nn.ServerInfo,
        short_names,
        version_bytes,
        st.tuples(st.integers(0, 2), *[st.integers(0, 255)] * 3),
    ),
    st.builds(nn.Connect, short_names, version_bytes, version_bytes, st.booleans(), version_bytes),
    st.builds(nn.Connect, short_names, version_bytes, version_bytes),
    st.builds(nn.Discovery, short_names, version_bytes, version_bytes),
    st.builds(nn.Request, names),
    st.just(nn.RequestModelDef()),
    st.just(nn.KeepAlive()),
    st.builds(nn.EchoRequest, u64s),
    st.builds(nn.EchoResponse, u64s, u64s),
)


@settings(max_examples=300, deadline=None)
@given(msg=messages)
def test_other_messages_round_trip(msg: nn.Message) -> None:
    assert nn.decode(nn.encode(msg, V41), V41) == msg


# ---------------------------------------------------------------------------------------------
# Truncation at every byte offset
# ---------------------------------------------------------------------------------------------


def truncation_cases() -> list[tuple[str, bytes, nn.Version]]:
    """Every vector (NatNet 3.0) plus hand-packed 4.1 frame and model definitions."""
    cases = [("frame 4.1", hand_frame_41(), V41)]
    datasets41 = [*other_datasets(V41), (1, rb_description(b"body", 12, V41))]
    cases.append(("modeldef 4.1", modeldef(datasets41, V41), V41))
    cases += [(name, vector(name), V30) for name in VECTOR_NAMES]
    return cases


@pytest.mark.parametrize(
    ("name", "data", "version"), truncation_cases(), ids=lambda x: x if isinstance(x, str) else ""
)
def test_every_truncation_raises_decode_error(name: str, data: bytes, version: nn.Version) -> None:
    for cut in range(len(data)):
        short = data[:cut]
        err = decode_error(short, version)  # the header still claims the full length
        assert err.offset in (0, 2)
        if cut < 4:
            continue
        err = decode_error(with_length(short), version)  # a consistent header: the body is short
        assert 4 <= err.offset <= cut, (cut, str(err))
        assert err.field
        assert f"offset {err.offset}" in str(err)
        assert err.message_type == nn.MessageId(struct.unpack_from("<H", data)[0]).name


# ---------------------------------------------------------------------------------------------
# Each kind of bad input, by hand: the error names message type, field and byte offset
# ---------------------------------------------------------------------------------------------

# mocapframe.bin layout: header 0-4, frame number 4, marker-set count 8, legacy count 12 and
# markers 16-76, rigid-body count 76 and body 80-118 (id 80, x 84 y 88 z 92, qx 96 qy 100 qz
# 104 qw 108, error 112, params 116), skeleton count 118, labeled count 122 and markers 126-282,
# force plates 282, devices 286, suffix 290: timecode, subframe 294, timestamp 298, stamps 306
# 314 322, params 330, end tag 332.


def test_truncated_frame_names_the_section() -> None:
    err = decode_error(with_length(vector("mocapframe.bin")[:100]))
    assert_names(err, "FRAMEOFDATA", "rigid_bodies count", 76)
    err = decode_error(with_length(vector("mocapframe.bin")[:326]))
    assert_names(err, "FRAMEOFDATA", "stamp_transmit", 322)
    err = decode_error(with_length(vector("mocapframe.bin")[:6]))
    assert_names(err, "FRAMEOFDATA", "frame_number", 4)


@pytest.mark.parametrize(
    ("offset", "field"),
    [
        (8, "marker_sets count"),
        (12, "legacy_markers count"),
        (76, "rigid_bodies count"),
        (122, "labeled_markers count"),
        (282, "force_plates count"),
        (286, "devices count"),
    ],
)
def test_count_larger_than_the_bytes_left(offset: int, field: str) -> None:
    err = decode_error(patched(vector("mocapframe.bin"), offset, "<I", 1000))
    assert_names(err, "FRAMEOFDATA", field, offset)
    assert "1000 records" in err.reason


def test_huge_counts_allocate_nothing() -> None:
    frame = hand_frame_41()
    # counts in hand_frame_41: marker sets 8, the set's markers 21, legacy 37, rigid bodies 57,
    # skeletons 103, the skeleton's bones 115, assets 157, the asset's bodies 169 and markers
    # 211, labeled 241, force plates 301, the plate's channels 313, its first channel's samples
    # 317, devices 333
    huge = 0x7FFFFFFF
    tracemalloc.start()
    try:
        for offset in (8, 21, 37, 57, 103, 115, 157, 169, 211, 241, 301, 313, 317, 333):
            decode_error(patched(frame, offset, "<I", huge), V41)
        decode_error(patched(modeldef([], V41), 4, "<I", huge), V41)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64 * 1024


def test_huge_count_errors_name_the_nested_field() -> None:
    err = decode_error(patched(hand_frame_41(), 115, "<I", 0x7FFFFFFF), V41)
    assert_names(err, "FRAMEOFDATA", "skeletons[0].rigid_bodies count", 115)
    err = decode_error(patched(hand_frame_41(), 211, "<I", 0x7FFFFFFF), V41)
    assert_names(err, "FRAMEOFDATA", "assets[0].markers count", 211)
    err = decode_error(patched(hand_frame_41(), 317, "<I", 0x7FFFFFFF), V41)
    assert_names(err, "FRAMEOFDATA", "force_plates[0].channels[0] count", 317)


def frame_41_with_one_body() -> bytes:
    """A 4.1 frame whose only non-empty section is one rigid body (byte count at offset 28)."""
    frame = nn.FrameOfData(1, rigid_bodies=(nn.RigidBody(1, (0, 0, 0), (1, 0, 0, 0)),))
    return nn.encode(frame, V41)


def test_byte_count_disagreeing_with_its_section() -> None:
    data = frame_41_with_one_body()
    assert struct.unpack_from("<ii", data, 24) == (1, 38)
    err = decode_error(patched(data, 28, "<i", 39), V41)
    assert_names(err, "FRAMEOFDATA", "rigid_bodies byte count", 28)
    assert "section takes 38" in err.reason
    err = decode_error(patched(data, 28, "<i", 10_000), V41)
    assert_names(err, "FRAMEOFDATA", "rigid_bodies byte count", 28)
    err = decode_error(patched(data, 20, "<i", 4), V41)  # legacy markers: 0 records, 4 bytes
    assert_names(err, "FRAMEOFDATA", "legacy_markers byte count", 20)


def test_modeldef_dataset_byte_count_disagreeing() -> None:
    data = modeldef([(1, rb_description(b"body", 12, V41))], V41)
    err = decode_error(patched(data, 12, "<i", struct.unpack_from("<i", data, 12)[0] - 1), V41)
    assert_names(err, "MODELDEF", "datasets[0] byte count", 12)
    err = decode_error(patched(data, 12, "<i", 5000), V41)
    assert_names(err, "MODELDEF", "datasets[0] byte count", 12)


def test_modeldef_unknown_dataset_type_before_41() -> None:
    err = decode_error(modeldef([(9, b"")], V30), V30)
    assert_names(err, "MODELDEF", "datasets[0].type", 8)


@pytest.mark.parametrize("message_id", [3, 6, 8, 9, 11, 99, 0xFFFF])
def test_unknown_message_id(message_id: int) -> None:
    err = decode_error(struct.pack("<HH", message_id, 0))
    assert_names(err, "NatNet", "message id", 0)
    assert f"unknown message id {message_id}" in str(err)


@pytest.mark.parametrize("change", [b"\0", b"\0" * 7])
def test_header_length_disagreeing_with_the_datagram(change: bytes) -> None:
    data = vector("mocapframe.bin")
    for datagram in (data + change, data[: -len(change)]):
        err = decode_error(datagram)
        assert_names(err, "FRAMEOFDATA", "header payload length", 2)


def test_datagram_shorter_than_a_header() -> None:
    for size in range(4):
        assert_names(decode_error(bytes(size)), "NatNet", "header", 0)


@pytest.mark.parametrize(
    ("offset", "value", "field"),
    [
        (84, math.nan, "rigid_bodies[0].position"),
        (92, math.inf, "rigid_bodies[0].position"),
        (108, -math.inf, "rigid_bodies[0].orientation"),
        (112, math.nan, "rigid_bodies[0].mean_error"),
    ],
)
def test_non_finite_float_in_a_rigid_body(offset: int, value: float, field: str) -> None:
    err = decode_error(patched(vector("mocapframe.bin"), offset, "<f", value))
    assert_names(err, "FRAMEOFDATA", field, offset)
    assert "non-finite" in err.reason


def test_non_finite_bones_assets_and_timestamp() -> None:
    data = hand_frame_41()
    # bone 0 of skeleton 0 starts at 119 (its qw at 147); asset 0's body at 173 (its x at 177);
    # the 4.1 suffix is 54 bytes with the timestamp 8 bytes in
    err = decode_error(patched(data, 147, "<f", math.nan), V41)
    assert_names(err, "FRAMEOFDATA", "skeletons[0].rigid_bodies[0].orientation", 147)
    err = decode_error(patched(data, 177, "<f", math.inf), V41)
    assert_names(err, "FRAMEOFDATA", "assets[0].rigid_bodies[0].position", 177)
    timestamp_at = len(data) - 46
    assert struct.unpack_from("<d", data, timestamp_at) == (99.5,)
    err = decode_error(patched(data, timestamp_at, "<d", math.nan), V41)
    assert_names(err, "FRAMEOFDATA", "timestamp", timestamp_at)


def test_trailing_bytes_after_the_end_tag() -> None:
    err = decode_error(with_length(vector("mocapframe.bin") + b"\0\0"))
    assert_names(err, "FRAMEOFDATA", "end of payload", 336)


def test_bad_names() -> None:
    data = hand_frame_41()
    err = decode_error(patched(data, 16, "<B", 0xFF), V41)  # marker set name "hand" -> "\xffand"
    assert_names(err, "FRAMEOFDATA", "marker_sets[0].name", 16)
    assert "not UTF-8" in err.reason
    err = decode_error(with_length(struct.pack("<HH", 2, 3) + b"abc"))
    assert_names(err, "REQUEST", "command", 4)
    err = decode_error(with_length(b"\x01\x00\x00\x00" + b"x" * 279))
    assert_names(err, "SERVERINFO", "app_name", 4)


def test_unsupported_version() -> None:
    err = decode_error(hand_frame_41(), (2, 9))
    assert_names(err, "FRAMEOFDATA", "version", 0)
    err = decode_error(modeldef([], V30), (2, 9))
    assert_names(err, "MODELDEF", "version", 0)


def test_client_message_payload_sizes() -> None:
    err = decode_error(struct.pack("<HH", 10, 1) + b"\0")
    assert_names(err, "KEEPALIVE", "end of payload", 4)
    err = decode_error(struct.pack("<HH", 12, 4) + bytes(4))
    assert_names(err, "ECHO_REQUEST", "client_timestamp", 4)
    hello = nn.encode(nn.Connect("Ping", requested_version=(4, 1, 0, 0)), V41)
    err = decode_error(with_length(hello + b"\0"))
    assert_names(err, "CONNECT", "padding", 273)
    err = decode_error(with_length(hello[:270]))
    assert_names(err, "CONNECT", "requested_version", 269)


# ---------------------------------------------------------------------------------------------
# Encoding refuses what the version cannot carry
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("msg", "version", "complaint"),
    [
        (nn.FrameOfData(1, assets=(nn.Asset(1),)), V40, "assets need NatNet 4.1"),
        (nn.FrameOfData(1, precision_timestamp_secs=1), V40, "precision timestamp"),
        (nn.FrameOfData(1, timestamp=math.inf), V41, "non-finite timestamp"),
        (
            nn.FrameOfData(1, rigid_bodies=(nn.RigidBody(1, (math.nan, 0, 0), nn.IDENTITY),)),
            V41,
            "non-finite",
        ),
        (nn.FrameOfData(1, marker_sets=(nn.MarkerSet("a\0b"),)), V41, "contains NUL"),
        (
            nn.FrameOfData(1, rigid_bodies=(nn.RigidBody(1, (1e39, 0, 0), nn.IDENTITY),)),
            V41,
            "FRAMEOFDATA",
        ),
        (
            nn.FrameOfData(1, rigid_bodies=(nn.RigidBody(2**40, (0, 0, 0), nn.IDENTITY),)),
            V41,
            "FRAMEOFDATA",
        ),
        (nn.FrameOfData(1, legacy_markers=((0.0, 0.0, 0.0),) * 6000), V41, "exceeds 65535"),
        (nn.FrameOfData(1), (2, 9), "not supported"),
        (nn.ModelDef((nn.RigidBodyDescription("a", 1, orientation=(0, 1, 0, 0)),)), V41, "4.2"),
        (
            nn.ModelDef(
                (nn.RigidBodyDescription("a", 1, markers=(nn.RigidBodyMarker((0, 0, 0), 1, "m"),)),)
            ),
            V31,
            "4.0",
        ),
        (nn.ModelDef(), (2, 9), "not supported"),
        (nn.ServerInfo("x" * 256, (0, 0, 0, 0), (2, 0, 0, 0)), V41, "longer than 255"),
        (nn.ServerInfo("m", (0, 0, 0, 0), (3, 0, 0, 0)), V41, "needs clock"),
        (nn.ServerInfo("m", (0, 0, 0, 0), (2, 0, 0, 0), data_port=1), V41, "need NatNet 3.0"),
        (
            nn.ServerInfo("m", (0, 0, 0, 0), (3, 0, 0, 0), 1, 1, True, "239.1"),
            V41,
            "multicast_group",
        ),
        (nn.Connect("Ping", subscribed_data_only=True), V41, "requested_version"),
        (nn.Request("a\0"), V41, "contains NUL"),
        (nn.EchoRequest(-1), V41, "ECHO_REQUEST"),
    ],
)
def test_encode_refuses(msg: nn.Message, version: nn.Version, complaint: str) -> None:
    with pytest.raises(nn.EncodeError, match=complaint):
        nn.encode(msg, version)


def test_encode_refuses_non_messages() -> None:
    with pytest.raises(nn.EncodeError, match="not a NatNet message"):
        nn.encode(nn.RigidBody(1, (0, 0, 0), nn.IDENTITY), V41)  # type: ignore[arg-type]
