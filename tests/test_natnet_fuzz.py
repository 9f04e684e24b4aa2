"""Fuzzing protocol.natnet: random and mutated datagrams raise DecodeError and nothing else."""

import random
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import natnet as nn

pytestmark = pytest.mark.fuzz  # hypothesis campaigns: the fast loop leaves them to CI

VECTORS = Path(__file__).parent.parent.parent / "shared" / "vectors" / "natnet-3.0"
VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1), (4, 2)]
PACKETS_PER_TYPE = 10_000
INTERESTING_WORDS = (0, 1, 2, 3, 0xFF, 0x7FFF, 0xFFFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF)


def encoded_seeds() -> dict[int, list[bytes]]:
    """Well-formed datagrams of every message type, in every layout, from our encoder."""
    body = nn.RigidBody(1, (0.5, 1.0, -1.5), (1.0, 0.0, 0.0, 0.0), 0.001, 1)
    marker = nn.LabeledMarker(1 << 16 | 2, (0.1, 0.2, 0.3), 0.02, 10, 0.001)

    def frame(assets: bool) -> nn.FrameOfData:
        return nn.FrameOfData(
            5,
            marker_sets=(nn.MarkerSet("set", ((1.0, 2.0, 3.0),)),),
            legacy_markers=((1.0, 1.0, 1.0),),
            rigid_bodies=(body, body),
            skeletons=(nn.Skeleton(2, (body,)),),
            assets=(nn.Asset(3, (body,), (marker,)),) if assets else (),
            labeled_markers=(marker,) * 3,
            force_plates=(nn.ForcePlate(4, ((1.0, 2.0),)),),
            devices=(nn.Device(5, ((3.0,), ())),),
            timestamp=1.5,
            precision_timestamp_secs=9 if assets else 0,
        )

    description = nn.RigidBodyDescription(
        "body", 1, -1, (0.0, 0.1, 0.2), markers=(nn.RigidBodyMarker((1.0, 0.0, 0.0), 7),)
    )
    seeds: dict[int, list[bytes]] = {int(m): [] for m in nn.MessageId}
    for version in VERSIONS:
        seeds[nn.MessageId.FRAMEOFDATA].append(nn.encode(frame(version >= (4, 1)), version))
        seeds[nn.MessageId.MODELDEF].append(nn.encode(nn.ModelDef((description,) * 2), version))
    others: list[nn.Message] = [
        nn.ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10**7, 1511, True, "239.255.42.99"),
        nn.ServerInfo("Motive", (1, 0, 0, 0), (2, 9, 0, 0)),
        nn.Connect("Ping", requested_version=(4, 1, 0, 0)),
        nn.Connect("NatNetLib", (4, 1, 0, 0), (4, 1, 0, 0)),
        nn.Discovery("NatNetLib", (4, 1, 0, 0), (4, 1, 0, 0)),
        nn.Request("Bitstream,4.1"),
        nn.RequestModelDef(),
        nn.KeepAlive(),
        nn.EchoRequest(123456789),
        nn.EchoResponse(123456789, 987654321),
    ]
    for msg in others:
        seeds[msg.message_id].append(nn.encode(msg, (4, 1)))
    if VECTORS.is_dir():
        for path in sorted(VECTORS.glob("*.bin")):
            data = path.read_bytes()
            seeds[struct.unpack_from("<H", data)[0]].append(data)
    return seeds


SEEDS = encoded_seeds()


def mutate(rng: random.Random, data: bytes, others: list[bytes]) -> bytes:
    """One to four random edits of a datagram, then usually a header made consistent again."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        edit = rng.randrange(7)
        pos = rng.randrange(len(out) + 1)
        if edit == 0 and out:  # flip a bit
            i = rng.randrange(len(out))
            out[i] ^= 1 << rng.randrange(8)
        elif edit == 1 and out:  # a random byte
            out[rng.randrange(len(out))] = rng.randrange(256)
        elif edit == 2 and len(out) >= 8:  # an interesting 32-bit word (counts, byte counts)
            struct.pack_into(
                "<I", out, rng.randrange(4, len(out) - 3), rng.choice(INTERESTING_WORDS)
            )
        elif edit == 3:  # truncate
            del out[pos:]
        elif edit == 4:  # insert random bytes
            out[pos:pos] = rng.randbytes(rng.randint(1, 16))
        elif edit == 5:  # delete a run
            del out[pos : pos + rng.randint(1, 16)]
        else:  # splice in a piece of another seed of the same type
            other = rng.choice(others)
            start = rng.randrange(len(other) + 1)
            out[pos:] = other[start:]
    if len(out) >= 4 and rng.random() < 0.9:
        struct.pack_into("<H", out, 2, min(len(out) - 4, 0xFFFF))
    return bytes(out)


def random_datagram(rng: random.Random, message_id: int) -> bytes:
    """A datagram of the given type with a consistent header and a random payload."""
    size = rng.choice((0, 1, 4, 8, 16, rng.randrange(600)))
    if rng.random() < 0.5:
        payload = rng.randbytes(size)
    else:  # small numbers make plausible counts
        payload = bytes(rng.choice((0, 0, 0, 1, 2, 255)) for _ in range(size))
    return struct.pack("<HH", message_id, len(payload)) + payload


def check(datagram: bytes, version: nn.Version) -> None:
    """Decoding raises DecodeError or yields a message that re-encodes."""
    try:
        msg = nn.decode(datagram, version)
    except nn.DecodeError as err:
        assert err.message_type
        assert err.field
        assert 0 <= err.offset <= len(datagram)
        return
    nn.encode(msg, version)


@pytest.mark.parametrize(
    "message_id", [int(m) for m in nn.MessageId], ids=[m.name for m in nn.MessageId]
)
def test_random_and_mutated_packets_raise_only_decode_error(message_id: int) -> None:
    rng = random.Random(0x4E4E + message_id)
    seeds = SEEDS[message_id]
    for i in range(PACKETS_PER_TYPE):
        if i % 4 == 0:
            datagram = random_datagram(rng, message_id)
        else:
            datagram = mutate(rng, rng.choice(seeds), seeds)
        check(datagram, rng.choice(VERSIONS))


def test_random_bytes_raise_only_decode_error() -> None:
    rng = random.Random(1510)
    for _ in range(PACKETS_PER_TYPE):
        check(rng.randbytes(rng.randrange(64)), rng.choice(VERSIONS))


@settings(max_examples=1500, deadline=None)
@given(
    message_id=st.sampled_from([int(m) for m in nn.MessageId]),
    payload=st.binary(max_size=400),
    version=st.sampled_from(VERSIONS),
)
def test_hypothesis_payloads_raise_only_decode_error(
    message_id: int, payload: bytes, version: nn.Version
) -> None:
    check(struct.pack("<HH", message_id, len(payload)) + payload, version)


@settings(max_examples=1500, deadline=None)
@given(data=st.data(), version=st.sampled_from(VERSIONS))
def test_hypothesis_mutations_raise_only_decode_error(
    data: st.DataObject, version: nn.Version
) -> None:
    seed = data.draw(st.sampled_from([s for group in SEEDS.values() for s in group]))
    rng = random.Random(data.draw(st.integers(0, 2**32 - 1)))
    check(mutate(rng, seed, [seed]), version)
