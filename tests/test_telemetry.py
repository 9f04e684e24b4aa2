"""Tests for protocol.telemetry: wire layout, round trips, each validation error, fuzzing."""

import dataclasses
import math
from typing import Any

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.telemetry import (
    MAX_DATAGRAM_BYTES,
    MODES,
    REQUIRED_KEYS,
    SCHEMA_VERSION,
    Status,
    StatusError,
    TelemetryDecodeError,
    decode,
    encode,
)

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=2000)

STATUS = Status(
    t=12.5,
    mode="spherical",
    target_p=(1.0, -2.0, 1.5),
    target_q=(1.0, 0.0, 0.0, 0.0),
    robot_p=(0.75, -1.75, 1.25),
    robot_q=(0.5, 0.5, 0.5, 0.5),
    gesture="spherical",
    hold_progress=0.25,
    hold_remaining_s=2.25,
    faults=("mocap_stale",),
    mpc_ms=3.5,
    rejections={"other_address": 4},
    system_id=7,
    robot_name="alpha",
)


def wire() -> dict[str, Any]:
    """STATUS as a msgpack map written out by hand."""
    return {
        "v": 1,
        "t": 12.5,
        "mode": "spherical",
        "gesture": "spherical",
        "hold_progress": 0.25,
        "hold_remaining_s": 2.25,
        "target_p": [1.0, -2.0, 1.5],
        "target_q": [1.0, 0.0, 0.0, 0.0],
        "robot_p": [0.75, -1.75, 1.25],
        "robot_q": [0.5, 0.5, 0.5, 0.5],
        "faults": ["mocap_stale"],
        "mpc_ms": 3.5,
        "rejections": {"other_address": 4},
        "system_id": 7,
        "robot_name": "alpha",
    }


def test_schema_version_is_one() -> None:
    assert SCHEMA_VERSION == 1


def test_encoded_map_is_the_documented_wire_format() -> None:
    data = encode(STATUS)
    assert data.startswith(b"\x8f\xa1v\x01")  # fixmap of 15 entries, then "v": 1
    assert msgpack.unpackb(data) == wire()


def test_decodes_a_map_built_by_hand() -> None:
    assert decode(msgpack.packb(wire())) == STATUS


def test_round_trip_of_an_idle_status_with_nils() -> None:
    idle = Status(0.0, "idle", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0, 0, 0), (1, 0, 0, 0))
    assert msgpack.unpackb(encode(idle))["gesture"] is None
    assert decode(encode(idle)) == idle


OPTIONAL = {
    "hand_p": (0.5, 0.0, 1.2),
    "hand_q": (0.0, 1.0, 0.0, 0.0),
    "shoulder_p": (0.2, 0.0, 1.4),
    "shoulder_q": (1.0, 0.0, 0.0, 0.0),
    "thrust_n": (7.5, 7.25, 7.5, 7.25),
    "servo_rad": (0.1, -0.1, 0.2, -0.2),
}
"""The keys added after schema 1, with values."""


def test_wire_keys_are_the_status_fields() -> None:
    fields = {f.name for f in dataclasses.fields(Status)}
    full = dataclasses.replace(STATUS, **OPTIONAL)  # type: ignore[arg-type]
    assert set(msgpack.unpackb(encode(full))) == fields | {"v"}


def test_unknown_optional_keys_are_not_sent_and_read_as_unknown() -> None:
    assert set(msgpack.unpackb(encode(STATUS))) == set(wire())
    assert all(getattr(decode(msgpack.packb(wire())), key) is None for key in OPTIONAL)


def test_optional_keys_round_trip() -> None:
    full = dataclasses.replace(STATUS, **OPTIONAL)  # type: ignore[arg-type]
    data = msgpack.unpackb(encode(full))
    assert {key: tuple(data[key]) for key in OPTIONAL} == OPTIONAL
    assert decode(encode(full)) == full


@pytest.mark.parametrize("key", sorted(OPTIONAL))
def test_bad_optional_value_names_the_key(key: str) -> None:
    bad = wire() | {key: [math.nan] * len(OPTIONAL[key])}
    with pytest.raises(TelemetryDecodeError, match=repr(key)):
        decode(msgpack.packb(bad))


def test_unknown_keys_are_tolerated() -> None:
    extended = wire() | {"battery_v": 15.2, "future": {"nested": [1, 2, None]}, "x": b"\x00"}
    assert decode(msgpack.packb(extended, use_bin_type=True)) == STATUS


def test_construction_normalises_numbers_and_arrays() -> None:
    status = dataclasses.replace(STATUS, t=3, target_p=[1, 2, 3], faults=["a", "b"])  # type: ignore[arg-type]
    assert (status.t, status.target_p, status.faults) == (3.0, (1.0, 2.0, 3.0), ("a", "b"))
    assert type(status.t) is float


def test_rejections_are_read_only() -> None:
    with pytest.raises(TypeError):
        STATUS.rejections["other_address"] = 0  # type: ignore[index]


finite = st.floats(allow_nan=False, allow_infinity=False)
statuses = st.builds(
    Status,
    t=finite,
    mode=st.sampled_from(MODES),
    target_p=st.tuples(finite, finite, finite),
    target_q=st.tuples(finite, finite, finite, finite),
    robot_p=st.tuples(finite, finite, finite),
    robot_q=st.tuples(finite, finite, finite, finite),
    gesture=st.none() | st.text(max_size=16),
    hold_progress=st.none() | st.floats(0.0, 1.0),
    hold_remaining_s=st.none() | st.floats(0.0, 1e9),
    faults=st.lists(st.text(max_size=16), max_size=4).map(tuple),
    mpc_ms=st.none() | st.floats(0.0, 1e6),
    rejections=st.dictionaries(st.text(max_size=16), st.integers(0, 2**64 - 1), max_size=6),
    hand_p=st.none() | st.tuples(finite, finite, finite),
    thrust_n=st.none() | st.tuples(finite, finite, finite, finite),
    system_id=st.none() | st.integers(1, 255),
    robot_name=st.none() | st.text(max_size=32),
)


@given(statuses)
@settings(FUZZ, max_examples=200)
def test_round_trip(status: Status) -> None:
    assert decode(encode(status)) == status


# --- validation: each bad field raises TelemetryDecodeError naming the key -----------------


@pytest.mark.parametrize(
    ("key", "value", "problem"),
    [
        ("v", 2, "schema 2, this reader knows schema 1"),
        ("v", "1", "schema '1'"),
        ("v", 1.0, "schema 1.0"),
        ("v", True, "schema True"),
        ("t", "now", "want a number, got str"),
        ("t", None, "want a number, got NoneType"),
        ("t", True, "want a number, got bool"),
        ("t", math.nan, "nan is not finite"),
        ("t", -math.inf, "-inf is not finite"),
        ("mode", "hover", "'hover' is not one of operation, locking"),
        ("mode", "Operation", "'Operation' is not one of"),
        ("mode", 3, "want a string, got int"),
        ("gesture", 5, "want a string, got int"),
        ("hold_progress", 1.5, "1.5 is outside [0.0, 1.0]"),
        ("hold_progress", -0.25, "-0.25 is outside [0.0, 1.0]"),
        ("hold_progress", math.nan, "nan is not finite"),
        ("hold_remaining_s", -1.0, "-1.0 is outside [0.0, inf]"),
        ("hold_remaining_s", "soon", "want a number, got str"),
        ("target_p", [1.0, 2.0], "want 3 numbers, got 2"),
        ("target_p", [1.0, 2.0, 3.0, 4.0], "want 3 numbers, got 4"),
        ("target_p", [1.0, math.nan, 0.0], "nan is not finite"),
        ("target_p", "abc", "want an array, got str"),
        ("target_p", {"x": 1.0}, "want an array, got dict"),
        ("target_q", [1.0, 0.0, 0.0], "want 4 numbers, got 3"),
        ("robot_q", [1.0, 0.0, 0.0, "0"], "want a number, got str"),
        ("robot_q", [1.0, 0.0, 0.0, math.inf], "inf is not finite"),
        ("faults", "mocap_stale", "want an array, got str"),
        ("faults", ["ok", 1], "want a string, got int"),
        ("mpc_ms", -1.0, "-1.0 is outside [0.0, inf]"),
        ("mpc_ms", math.inf, "inf is not finite"),
        ("rejections", [1], "want a map, got tuple"),
        ("rejections", {"a": -1}, "count of 'a' is -1, outside"),
        ("rejections", {"a": 1.5}, "count of 'a' must be an integer, got 1.5"),
        ("rejections", {"a": True}, "count of 'a' must be an integer, got True"),
        ("rejections", {b"a": 1}, "names must be strings, got b'a'"),
        ("system_id", 0, "0 is outside MAVLink's system ids 1..255"),
        ("system_id", 256, "256 is outside MAVLink's system ids 1..255"),
        ("system_id", 1.0, "want an integer, got float"),
        ("system_id", True, "want an integer, got bool"),
        ("robot_name", 3, "want a string, got int"),
    ],
)
def test_bad_value_names_the_key(key: str, value: object, problem: str) -> None:
    with pytest.raises(TelemetryDecodeError) as caught:
        decode(msgpack.packb(wire() | {key: value}, use_bin_type=True))
    assert caught.value.key == key
    assert caught.value.problem.startswith(problem)
    assert str(caught.value).startswith(f"telemetry key {key!r}: {problem}")


@pytest.mark.parametrize("key", ["v", *sorted(REQUIRED_KEYS)])
def test_missing_key_of_schema_one_is_named(key: str) -> None:
    incomplete = wire()
    del incomplete[key]
    with pytest.raises(TelemetryDecodeError, match=f"telemetry key '{key}': missing"):
        decode(msgpack.packb(incomplete))


def test_keys_added_after_schema_one_are_optional_and_absent_means_unknown() -> None:
    later = set(wire()) - REQUIRED_KEYS - {"v"}
    assert later >= {"hold_progress", "hold_remaining_s", "rejections", "system_id", "robot_name"}
    old = {key: value for key, value in wire().items() if key not in later}
    status = decode(msgpack.packb(old))
    assert all(getattr(status, key) is None for key in later)
    assert (status.mode, status.faults) == ("spherical", ("mocap_stale",))


def test_a_newer_status_of_the_same_major_version_is_read_without_its_new_keys() -> None:
    newer = wire() | {"battery_v": 15.2, "wind_n": [0.0, 1.0, 2.0]}
    assert decode(msgpack.packb(newer)) == STATUS


def test_another_major_version_is_refused_naming_both() -> None:
    with pytest.raises(TelemetryDecodeError) as caught:
        decode(msgpack.packb(wire() | {"v": 2}))
    assert str(caught.value) == (
        "telemetry key 'v': schema 2, this reader knows schema 1: not read"
    )


@pytest.mark.parametrize(
    ("data", "problem"),
    [
        (b"", "not one msgpack object"),
        (b"\xc1", "not one msgpack object"),  # the one byte msgpack never uses
        (msgpack.packb(wire()) + b"\x00", "not one msgpack object"),
        (msgpack.packb(wire())[:-1], "not one msgpack object"),
        (msgpack.packb([1, 2]), "want a map, got tuple"),
        (msgpack.packb({1: 2}), "not one msgpack object"),  # map keys must be strings
        (b"\x00" * (MAX_DATAGRAM_BYTES + 1), "8193 bytes, over 8192"),
    ],
)
def test_bad_datagram(data: bytes, problem: str) -> None:
    with pytest.raises(TelemetryDecodeError) as caught:
        decode(data)
    assert caught.value.key is None
    assert caught.value.problem.startswith(problem)


def padded(size: int) -> bytes:
    """A valid datagram of exactly size bytes (size > 600), grown by an unknown string key."""
    base = len(msgpack.packb(wire() | {"pad": "x" * 256}))  # 256..65535 bytes: 3-byte header
    return msgpack.packb(wire() | {"pad": "x" * (256 + size - base)})


def test_size_limit_is_inclusive() -> None:
    assert len(padded(MAX_DATAGRAM_BYTES)) == MAX_DATAGRAM_BYTES
    assert decode(padded(MAX_DATAGRAM_BYTES)) == STATUS
    with pytest.raises(TelemetryDecodeError, match="8193 bytes, over 8192"):
        decode(padded(MAX_DATAGRAM_BYTES + 1))


# --- encoding refuses what must not leave the process -----------------------------------------


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("t", math.nan),
        ("target_p", (0.0, math.inf, 0.0)),
        ("robot_q", (math.nan, 0.0, 0.0, 0.0)),
        ("mpc_ms", math.nan),
        ("hold_progress", math.nan),
        ("mode", "hover"),
        ("rejections", {"a": 2**64}),
    ],
)
def test_invalid_status_cannot_be_built_or_encoded(key: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"telemetry key '{key}'") as caught:
        encode(dataclasses.replace(STATUS, **{key: value}))
    assert isinstance(caught.value, StatusError)


def test_oversize_status_is_not_encoded() -> None:
    with pytest.raises(ValueError, match="over 8192"):
        encode(dataclasses.replace(STATUS, faults=("x" * MAX_DATAGRAM_BYTES,)))


# --- fuzzing: nothing but TelemetryDecodeError escapes -------------------------------------


def check_datagram(data: bytes) -> None:
    """Decode data: it either gives a Status or raises TelemetryDecodeError, nothing else."""
    try:
        status = decode(data)
    except TelemetryDecodeError:
        return
    assert decode(encode(status)) == status


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text()
    | st.binary(),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5)
    ),
    max_leaves=12,
)


@pytest.mark.fuzz
@given(st.sampled_from(list(wire())), msgpack_values)
@settings(FUZZ, max_examples=800)
def test_fuzz_one_value_replaced(key: str, value: object) -> None:
    check_datagram(msgpack.packb(wire() | {key: value}, use_bin_type=True))


@pytest.mark.fuzz
@given(st.binary(max_size=64) | st.binary(max_size=64).map(lambda tail: b"\x8d\xa1v\x01" + tail))
@FUZZ
def test_fuzz_random_bytes(data: bytes) -> None:
    check_datagram(data)


@pytest.mark.fuzz
@given(st.lists(st.tuples(st.integers(0, 1 << 12), st.integers(1, 255)), min_size=1, max_size=4))
@FUZZ
def test_fuzz_flipped_and_truncated_bytes(flips: list[tuple[int, int]]) -> None:
    data = bytearray(encode(STATUS))
    for where, mask in flips:
        data[where % len(data)] ^= mask
    check_datagram(bytes(data))
    check_datagram(bytes(data[: flips[0][0] % len(data)]))


def test_pose_fields_may_be_none_before_the_first_robot_pose() -> None:
    status = Status(t=1.0, mode="idle", target_p=None, target_q=None, robot_p=None, robot_q=None)
    back = decode(encode(status))
    assert (back.target_p, back.target_q, back.robot_p, back.robot_q) == (None, None, None, None)
