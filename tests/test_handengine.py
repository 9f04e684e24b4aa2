"""Tests for protocol.handengine: hand-worked bytes, python-osc interop, rejections, fuzzing."""

import math
import socket
import struct
from collections.abc import Iterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pythonosc.osc_bundle import OscBundle as PyOscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY as PY_IMMEDIATELY
from pythonosc.osc_bundle_builder import OscBundleBuilder
from pythonosc.osc_message import OscMessage as PyOscMessage
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import SimpleUDPClient

from protocol.handengine import (
    DEFAULT_ADDRESS,
    DEFAULT_N_ARGS,
    IMMEDIATELY,
    MAX_BUNDLE_DEPTH,
    REASONS,
    FingerMap,
    Flexion,
    GloveDecoder,
    OscArg,
    OscBundle,
    OscDecodeError,
    OscMessage,
    OscPacket,
    Rejection,
    encode_bundle,
    encode_flexion,
    encode_message,
    parse_packet,
    timetag_to_unix,
)

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=5000)
ONE_EACH = FingerMap(thumb=(0,), index=(1,), middle=(2,), ring=(3,), little=(4,))
# 2023-11-14T22:13:20.5Z: NTP seconds 1_700_000_000 + 2_208_988_800, fraction one half.
HALF_PAST = (3_908_988_800 << 32) | (1 << 31)


def hand_engine_args() -> list[tuple[OscArg, str]]:
    """A slider message as Hand Engine lays it out, with nulls in the unused bend-3 slots."""
    sliders: list[tuple[OscArg, str]] = [(9.0, "f")] * 21  # unused sliders: 9.0 everywhere
    for i in (7, 11, 14, 17, 20, 22, 23, 24, 25):
        sliders[i - 5] = (-(2**31), "i")
    used = {5: 0.5, 6: 0.25, 8: 0.125, 9: 1.0, 10: 0.5, 12: 0.75, 13: 0.75}
    used |= {15: 0.0625, 16: 0.0625, 18: 2.0, 19: -0.5}
    for i, value in used.items():
        sliders[i - 5] = (value, "f")
    header = [(4321, "i"), (0, "i"), (2, "i"), ("ab12cd", "s"), ("C", "s")]
    return header + sliders


# thumb 0.5+0.25+0.125, index 1+0.5, middle 0.75+0.75, ring 0.0625*2, little 2-0.5
HAND_ENGINE_FLEXION = (0.875, 1.5, 1.5, 0.125, 1.5)


def py_message(address: str, args: list[tuple[OscArg, str]]) -> PyOscMessage:
    """A message built by python-osc's own builder with explicit type tags."""
    builder = OscMessageBuilder(address)
    for value, tag in args:
        builder.add_arg(value, tag)
    return builder.build()


def floats(address: str, values: list[float]) -> bytes:
    """A float-only message built by python-osc (which, unlike ours, lets NaN and Inf through)."""
    return py_message(address, [(v, "f") for v in values]).dgram


# --- bytes worked out by hand ---------------------------------------------------------------


def test_tiny_message_by_hand() -> None:
    data = b"/a\x00\x00" + b",if\x00" + b"\x00\x00\x00\x07" + b"\x3f\xc0\x00\x00"  # 7, 1.5
    assert parse_packet(data) == OscMessage("/a", "if", (7, 1.5))
    assert encode_message("/a", [7, 1.5]) == data


def test_every_supported_tag_by_hand() -> None:
    data = (
        b"/xyz\x00\x00\x00\x00"  # 4 characters + NUL, padded to 8
        + b",hdsbTFN\x00\x00\x00\x00"  # 8 characters + NUL, padded to 12
        + b"\xff\xff\xff\xff\xff\xff\xff\xfe"  # h: -2
        + b"\x3f\xd0\x00\x00\x00\x00\x00\x00"  # d: 0.25
        + b"hi\x00\x00"  # s
        + b"\x00\x00\x00\x05\x01\x02\x03\x04\x05\x00\x00\x00"  # b: 5 bytes + 3 padding
    )
    expected = (-2, 0.25, "hi", b"\x01\x02\x03\x04\x05", True, False, None)
    assert parse_packet(data) == OscMessage("/xyz", "hdsbTFN", expected)


def test_message_without_type_tag_string_has_no_arguments() -> None:
    assert parse_packet(b"/ping\x00\x00\x00") == OscMessage("/ping", "", ())
    assert parse_packet(b"/ping\x00\x00\x00,\x00\x00\x00") == OscMessage("/ping", "", ())


def test_bundle_by_hand() -> None:
    message = b"/a\x00\x00,f\x00\x00\x40\x00\x00\x00"  # /a 2.0, 12 bytes
    data = b"#bundle\x00" + b"\x83\xaa\x7e\x80\x80\x00\x00\x00" + b"\x00\x00\x00\x0c" + message
    bundle = parse_packet(data)
    assert bundle == OscBundle(0x83AA7E80_80000000, (OscMessage("/a", "f", (2.0,)),))
    assert isinstance(bundle, OscBundle)
    assert timetag_to_unix(bundle.timetag) == 0.5  # 0x83aa7e80 s is 1970-01-01 in NTP time
    assert encode_bundle([message], 0x83AA7E80_80000000) == data


def test_glove_message_by_hand() -> None:
    data = (
        b"/g\x00\x00,fffff\x00\x00"
        + b"\x3f\x80\x00\x00\x40\x00\x00\x00\x3f\x00\x00\x00\xbf\xc0\x00\x00\x3e\x80\x00\x00"
    )
    assert GloveDecoder("/g", ONE_EACH).decode(data) == Flexion((1.0, 2.0, 0.5, -1.5, 0.25))


def test_timetag_immediately_has_no_unix_time() -> None:
    assert timetag_to_unix(IMMEDIATELY) is None
    assert timetag_to_unix(HALF_PAST) == 1_700_000_000.5


# --- python-osc interop ---------------------------------------------------------------------


def test_decodes_python_osc_builder_message_laid_out_as_hand_engine() -> None:
    data = py_message(DEFAULT_ADDRESS, hand_engine_args()).dgram
    assert GloveDecoder().decode(data) == Flexion(HAND_ENGINE_FLEXION)


def test_decodes_python_osc_nested_bundle_last_match_wins() -> None:
    outer = OscBundleBuilder(PY_IMMEDIATELY)
    outer.add_content(py_message(DEFAULT_ADDRESS, [(1.0, "f")] * DEFAULT_N_ARGS))
    inner = OscBundleBuilder(1_700_000_000.5)
    inner.add_content(py_message(DEFAULT_ADDRESS, hand_engine_args()))
    inner.add_content(py_message("/v1/performer/all", [(1, "i"), (1, "i"), ("bob", "s")]))
    outer.add_content(inner.build())
    decoder = GloveDecoder()
    assert decoder.decode(outer.build().dgram) == Flexion(HAND_ENGINE_FLEXION, HALF_PAST)
    assert decoder.counts["other_address"] == 1


@pytest.fixture
def receiver() -> Iterator[socket.socket]:
    """A UDP socket on a free loopback port that gives up on a missing datagram after 5 s."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(5.0)
        yield sock


def test_decodes_what_simple_udp_client_sends(receiver: socket.socket) -> None:
    client = SimpleUDPClient("127.0.0.1", receiver.getsockname()[1])
    client.send_message(DEFAULT_ADDRESS, [value for value, _ in hand_engine_args()])
    bundle = OscBundleBuilder(1_700_000_000.5)
    bundle.add_content(py_message(DEFAULT_ADDRESS, hand_engine_args()))
    client.send(bundle.build())
    decoder = GloveDecoder()
    assert decoder.decode(receiver.recv(65536)) == Flexion(HAND_ENGINE_FLEXION)
    assert decoder.decode(receiver.recv(65536)) == Flexion(HAND_ENGINE_FLEXION, HALF_PAST)


def test_python_osc_parses_our_message() -> None:
    args: list[OscArg] = [1, -(2**40), 1.5, "héllo", b"\x00\x01", b"", True, False, None]
    data = encode_message("/x/y", args)
    assert PyOscMessage(data).address == "/x/y"
    assert PyOscMessage(data).params == args
    assert parse_packet(data) == OscMessage("/x/y", "ihfsbbTFN", tuple(args))


def test_python_osc_parses_our_nested_bundle() -> None:
    inner = encode_bundle([encode_message("/b", [2])], HALF_PAST)
    data = encode_bundle([encode_message("/a", ["one"]), inner])
    outer = PyOscBundle(data)
    assert outer.timestamp == 0  # python-osc's IMMEDIATELY
    first, second = outer
    assert (first.address, first.params) == ("/a", ["one"])
    assert second.timestamp == 1_700_000_000.5
    assert [(m.address, m.params) for m in second] == [("/b", [2])]


def test_python_osc_parses_our_flexion_message() -> None:
    message = PyOscMessage(encode_flexion((1.5, 1.0, 0.5, 2.0, 0.25)))
    expected = [0.0] * 26
    expected[5] = expected[6] = expected[8] = 0.5  # thumb 1.5 over three sliders
    expected[9] = expected[10] = 0.5  # index 1.0 over two
    expected[12] = expected[13] = 0.25
    expected[15] = expected[16] = 1.0
    expected[18] = expected[19] = 0.125
    assert message.address == "/v1/animation/slider/all"
    assert message.params == expected


@given(
    st.lists(
        st.one_of(
            st.integers(-(2**63), 2**63 - 1),
            st.floats(width=32, allow_nan=False, allow_infinity=False),
            st.text(st.characters(blacklist_characters="\x00")),
            st.binary(),
            st.booleans(),
            st.none(),
        ),
        max_size=12,
    )
)
@settings(derandomize=True, database=None, deadline=None, max_examples=300)
def test_encode_message_round_trips_through_both_parsers(args: list[OscArg]) -> None:
    data = encode_message("/r", args)
    parsed = parse_packet(data)
    assert isinstance(parsed, OscMessage)
    assert list(parsed.args) == args
    assert PyOscMessage(data).params == args


@given(st.tuples(*[st.floats(-50.0, 50.0)] * 5))
@settings(derandomize=True, database=None, deadline=None, max_examples=300)
def test_encode_flexion_round_trips(flexion: tuple[float, ...]) -> None:
    result = GloveDecoder().decode(encode_flexion(flexion))
    assert isinstance(result, Flexion)
    assert result.timetag is None
    for got, want in zip(result.values, flexion, strict=True):
        assert math.isclose(got, want, rel_tol=1e-6, abs_tol=1e-6)


# --- rejections -----------------------------------------------------------------------------


def test_counts_start_at_zero_for_every_reason() -> None:
    assert GloveDecoder().counts == dict.fromkeys(REASONS, 0)


def sliders(**overrides: tuple[OscArg, str]) -> list[tuple[OscArg, str]]:
    """Twenty float sliders of 0.5 with some arguments replaced, keyed as a5, a6, ..."""
    args: list[tuple[OscArg, str]] = [(0.5, "f")] * 20
    for key, arg in overrides.items():
        args[int(key[1:])] = arg
    return args


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        (sliders()[:19], "too_few_args"),
        (sliders(a9=("open", "s")), "bad_type_tags"),
        (sliders(a5=(True, "T")), "bad_type_tags"),
        (sliders(a19=(None, "N")), "bad_type_tags"),
        (sliders(a13=(b"\x01", "b")), "bad_type_tags"),
        (sliders(a8=(-(2**31), "i")), "null_value"),
        (sliders(a6=(math.nan, "f")), "non_finite"),
        (sliders(a18=(-math.inf, "f")), "non_finite"),
        (sliders(a9=(1e308, "d"), a10=(1e308, "d")), "non_finite"),  # finite, but the sum is not
    ],
)
def test_rejects_matching_message(args: list[tuple[OscArg, str]], reason: str) -> None:
    decoder = GloveDecoder()
    result = decoder.decode(py_message(DEFAULT_ADDRESS, args).dgram)
    assert isinstance(result, Rejection)
    assert result.reason == reason
    assert decoder.counts == dict.fromkeys(REASONS, 0) | {reason: 1}


def test_accepts_ints_doubles_and_int64s_at_used_indices() -> None:
    args = sliders(a5=(3, "i"), a6=(0.25, "d"), a8=(2**40, "h"))
    result = GloveDecoder().decode(py_message(DEFAULT_ADDRESS, args).dgram)
    assert result == Flexion((3 + 0.25 + 2**40, 1.0, 1.0, 1.0, 1.0))


def test_ignores_unmapped_non_finite_and_non_numeric_arguments() -> None:
    args = sliders(a0=("x", "s"), a7=(math.nan, "f"), a11=(-(2**31), "i"), a17=(None, "N"))
    result = GloveDecoder().decode(py_message(DEFAULT_ADDRESS, args).dgram)
    assert result == Flexion((1.5, 1.0, 1.0, 1.0, 1.0))


def test_counts_messages_on_other_addresses() -> None:
    decoder = GloveDecoder()
    other = encode_message("/v1/performer/all", [1, 1, "bob"])
    detail = f"no message on {DEFAULT_ADDRESS}, 1 on others"
    assert decoder.decode(other) == Rejection("other_address", detail)
    result = decoder.decode(encode_bundle([other, encode_flexion([0.0] * 5), other]))
    assert result == Flexion((0.0,) * 5, IMMEDIATELY)
    assert decoder.counts["other_address"] == 3


def test_rejects_malformed_and_empty_bundles() -> None:
    decoder = GloveDecoder()
    malformed = decoder.decode(b"/v1/animation")
    assert malformed == Rejection("malformed", "address at offset 0: string has no NUL terminator")
    empty = decoder.decode(encode_bundle([encode_bundle([])]))
    assert empty == Rejection("empty_bundle", "the bundle holds no message")
    assert decoder.counts == dict.fromkeys(REASONS, 0) | {"malformed": 1, "empty_bundle": 1}


def test_last_matching_message_decides_even_when_it_is_bad() -> None:
    good = encode_flexion((1.5, 1.0, 1.0, 1.0, 1.0))
    bad = floats(DEFAULT_ADDRESS, [math.nan] * 20)
    decoder = GloveDecoder()
    assert decoder.decode(encode_bundle([bad, good])) == Flexion((1.5, 1.0, 1.0, 1.0, 1.0), 1)
    rejected = decoder.decode(encode_bundle([good, bad]))
    assert isinstance(rejected, Rejection)
    assert rejected.reason == "non_finite"


def test_finger_map_validation() -> None:
    assert FingerMap(thumb=[1, 2]).thumb == (1, 2)  # type: ignore[arg-type]
    for group in [(), (-1,), (True,), (1.0,), 3]:
        with pytest.raises(ValueError, match="finger map index"):
            FingerMap(index=group)  # type: ignore[arg-type]


# --- malformed OSC names the field and the offset -------------------------------------------

HEADER = b"#bundle\x00" + struct.pack(">Q", IMMEDIATELY)


def nested(levels: int) -> bytes:
    """Empty bundles nested levels deep."""
    data = encode_bundle([])
    for _ in range(levels - 1):
        data = encode_bundle([data])
    return data


@pytest.mark.parametrize(
    ("data", "field", "offset"),
    [
        (b"", "packet", 0),
        (b"abcd", "packet", 0),
        (b"/abc", "address", 0),
        (b"/a\x00", "address", 0),
        (b"/\xff\x00\x00", "address", 1),
        (b"/a\x00\x00if\x00\x00", "type tags", 4),
        (b"/a\x00\x00,fr\x00", "type tags", 6),
        (b"/a\x00\x00,f\x00\x00\x3f\x80", "argument 0 ('f')", 8),
        (
            b"/a\x00\x00,sff\x00\x00\x00\x00s\x00\x00\x00\x00\x00\x00\x00",
            "arguments 1-2 ('ff')",
            16,
        ),
        (b"/a\x00\x00,b\x00\x00\xff\xff\xff\xff", "argument 0 ('b')", 8),
        (b"/a\x00\x00,b\x00\x00\x00\x00", "argument 0 ('b')", 8),
        (b"/a\x00\x00,b\x00\x00\x00\x00\x00\x05abcd", "argument 0 ('b')", 8),
        (b"/a\x00\x00,\x00\x00\x00\x00\x00\x00\x00", "message", 8),
        (b"#bundle\x00\x00\x00", "bundle timetag", 8),
        (HEADER + b"\x00\x00", "bundle element size", 16),
        (HEADER + b"\xff\xff\xff\xfc", "bundle element size", 16),  # python-osc loops forever
        (HEADER + b"\x00\x00\x00\x03/a\x00\x00", "bundle element size", 16),
        (HEADER + b"\x00\x00\x00\x08/a\x00\x00", "bundle element size", 16),
        (HEADER + b"\x00\x00\x00\x04abc\x00", "packet", 20),
        (nested(MAX_BUNDLE_DEPTH + 1), "bundle", 20 * MAX_BUNDLE_DEPTH),
    ],
)
def test_malformed_osc_names_field_and_offset(data: bytes, field: str, offset: int) -> None:
    with pytest.raises(OscDecodeError) as caught:
        parse_packet(data)
    assert (caught.value.field, caught.value.offset) == (field, offset)
    assert str(caught.value).startswith(f"{field} at offset {offset}: ")


def test_depth_limit() -> None:
    assert isinstance(parse_packet(nested(MAX_BUNDLE_DEPTH)), OscBundle)
    with pytest.raises(OscDecodeError, match="deeper than 2"):
        parse_packet(nested(3), max_depth=2)


@pytest.mark.parametrize(
    "args",
    [[math.nan], [math.inf], [1e39], [2**64], ["a\x00b"], [object()], [1 + 2j]],
)
def test_encoder_refuses_what_osc_cannot_carry(args: list[OscArg]) -> None:
    with pytest.raises(ValueError):
        encode_message("/x", args)


def test_encoder_argument_checks() -> None:
    with pytest.raises(ValueError, match="start with '/'"):
        encode_message("x", [])
    with pytest.raises(ValueError, match="not an encoded OSC"):
        encode_bundle([b"/ab"])
    with pytest.raises(ValueError, match="64-bit"):
        encode_bundle([], timetag=2**64)
    with pytest.raises(ValueError, match="want 5 flexion values"):
        encode_flexion([1.0] * 4)
    with pytest.raises(ValueError, match="index 19 needs more than 19"):
        encode_flexion([1.0] * 5, n_args=19)


# --- fuzzing: nothing but OscDecodeError escapes, and accepted packets match python-osc -----


def py_view(data: bytes) -> object:
    """What python-osc makes of a packet, as comparable tuples."""
    if data.startswith(b"#bundle\x00"):
        return bundle_view(PyOscBundle(data))
    message = PyOscMessage(data)
    return ("message", message.address, tuple(map(value_view, message.params)))


def bundle_view(bundle: PyOscBundle) -> object:
    """A python-osc bundle as comparable tuples."""
    children = tuple(
        bundle_view(c)
        if isinstance(c, PyOscBundle)
        else ("message", c.address, tuple(map(value_view, c.params)))
        for c in bundle
    )
    return ("bundle", bundle.timestamp, children)


def our_view(packet: OscPacket) -> object:
    """Our packet as the same comparable tuples, timetags as python-osc reports them."""
    if isinstance(packet, OscMessage):
        return ("message", packet.address, tuple(map(value_view, packet.args)))
    unix = timetag_to_unix(packet.timetag)
    return ("bundle", 0 if unix is None else unix, tuple(map(our_view, packet.elements)))


def value_view(value: object) -> object:
    """An argument with its type, floats by their bits so that NaN equals NaN."""
    if isinstance(value, float):
        return ("float", struct.pack(">d", value))
    return (type(value).__name__, value)


def check_packet(data: bytes) -> None:
    """Parse data: only OscDecodeError may escape, and what parses agrees with python-osc."""
    try:
        packet = parse_packet(data)
    except OscDecodeError as exc:
        assert 0 <= exc.offset <= len(data)
    else:
        assert our_view(packet) == py_view(data)
    assert isinstance(GloveDecoder().decode(data), Flexion | Rejection)


CORPUS = [
    encode_flexion((0.5, 1.0, 1.5, 2.0, 2.5)),
    py_message(DEFAULT_ADDRESS, hand_engine_args()).dgram,
    encode_message("/all/tags", [-(2**40), 7, 0.25, "text", b"blob!", True, False, None]),
    py_message("/d", [(1e300, "d"), (-1.5, "d")]).dgram,
    encode_bundle([encode_message("/a", [1.0]), encode_bundle([encode_flexion([1.0] * 5)], 99)]),
    encode_bundle([nested(3), encode_message("/ping")]),
    b"/no/tags\x00\x00\x00\x00",
]

MUTATIONS = st.lists(
    st.tuples(
        st.sampled_from(["set", "insert", "delete", "truncate"]),
        st.integers(0, 1 << 16),
        st.binary(min_size=1, max_size=4),
    ),
    min_size=1,
    max_size=4,
)


def mutate(data: bytes, mutations: list[tuple[str, int, bytes]]) -> bytes:
    """Apply byte-level mutations at positions taken modulo the current length."""
    for kind, where, blob in mutations:
        at = where % (len(data) + 1)
        if kind == "set":
            data = data[:at] + blob + data[at + len(blob) :]
        elif kind == "insert":
            data = data[:at] + blob + data[at:]
        elif kind == "delete":
            data = data[:at] + data[at + len(blob) :]
        else:
            data = data[:at]
    return data


@pytest.mark.fuzz
@given(st.sampled_from(CORPUS), MUTATIONS)
@FUZZ
def test_fuzz_mutated_packets(data: bytes, mutations: list[tuple[str, int, bytes]]) -> None:
    check_packet(mutate(data, mutations))


@pytest.mark.fuzz
@given(
    st.one_of(
        st.binary(max_size=96),
        st.binary(max_size=96).map(lambda tail: b"/" + tail),
        st.binary(max_size=96).map(lambda tail: HEADER + tail),
    )
)
@FUZZ
def test_fuzz_random_bytes(data: bytes) -> None:
    check_packet(data)


def test_corpus_is_valid() -> None:
    for data in CORPUS:
        check_packet(data)
        parse_packet(data)
