"""Tests for teleopd.display: looks, state, render, the page and addresses (sans-I/O).

The helpers at the top (status, poll, Feeder, ROBOT) are shared with test_display_tmux, _web,
_websocket and test_source_lock.
"""

from __future__ import annotations

import argparse
import json
import socket
import time
import unicodedata
from collections.abc import Callable
from typing import Any, TypeVar

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.telemetry import MODES, Status, encode
from teleopd.display.font import HEIGHT, big_text
from teleopd.display.look import (
    BLACK,
    BLUE,
    FAULT_WORDS,
    GREEN,
    GREY,
    MODE_LOOKS,
    PURPLE,
    RED,
    STALE_AFTER_S,
    STALE_LOOK,
    YELLOW,
    Colour,
)
from teleopd.display.model import DisplayState
from teleopd.display.net import Receiver, parse_address
from teleopd.display.page import page
from teleopd.display.render import Frame, render
from teleopd.display.terminal import to_ansi

T = TypeVar("T")
WIDTH, HEIGHT_ROWS = 100, 30


def status(mode: str = "operation", **changes: Any) -> Status:
    """A valid status in mode, with fields overridden by changes."""
    fields: dict[str, Any] = {
        "t": 1.0,
        "mode": mode,
        "target_p": (0.0, 0.0, 1.0),
        "target_q": (1.0, 0.0, 0.0, 0.0),
        "robot_p": (0.0, 0.0, 1.0),
        "robot_q": (1.0, 0.0, 0.0, 0.0),
    }
    return Status(**(fields | changes))


def poll(probe: Callable[[], T], done: Callable[[T], bool], what: str, timeout: float = 10.0) -> T:
    """Call probe until done(result) or the deadline, then fail with the last result seen."""
    deadline = time.monotonic() + timeout
    while True:
        result = probe()
        if done(result):
            return result
        if time.monotonic() > deadline:
            raise AssertionError(
                f"timed out after {timeout} s waiting for {what}; last: {result!r}"
            )
        time.sleep(0.02)


class Feeder:
    """Sends telemetry datagrams to a display over loopback UDP."""

    def __init__(self, port: int) -> None:
        """Send to 127.0.0.1:port."""
        self.address = ("127.0.0.1", port)
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.source: tuple[str, int] = self.socket.getsockname()
        self.last_sent = 0.0

    def send(self, data: Status | bytes) -> None:
        """Send one status (encoded) or raw bytes, noting when."""
        self.socket.sendto(encode(data) if isinstance(data, Status) else data, self.address)
        self.last_sent = time.monotonic()

    def close(self) -> None:
        """Release the socket."""
        self.socket.close()


ROBOT = ("127.0.0.1", 40001)
"""The sender of the statuses the sans-I/O tests feed."""


def fresh(data: Status, now: float = 100.0) -> DisplayState:
    """A display state that received data from ROBOT at now."""
    state = DisplayState(listen="127.0.0.1:9870")
    assert state.receive(encode(data), now, ROBOT) == data
    return state


def text_of(frame: Frame) -> str:
    """All of a frame's rows as one string."""
    return "\n".join(frame.rows)


def test_every_mode_has_a_look_with_a_label_the_big_font_can_draw() -> None:
    assert set(MODE_LOOKS) == set(MODES)
    for look in (*MODE_LOOKS.values(), STALE_LOOK):
        assert len(big_text(look.label)) == HEIGHT


@pytest.mark.parametrize(
    ("mode", "background", "label"),
    [
        ("operation", RED, "OPERATION"),
        ("cartesian", BLUE, "CARTESIAN"),
        ("spherical", GREEN, "SPHERICAL"),
        ("locking", PURPLE, "LOCKING"),
        ("idle", BLACK, "IDLE"),
    ],
)
def test_each_mode_fills_the_screen_with_its_colour_and_big_label(
    mode: str, background: Colour, label: str
) -> None:
    frame = render(fresh(status(mode)), 100.1, WIDTH, HEIGHT_ROWS)
    assert frame.background == background
    assert frame.foreground != background
    assert all(row in frame.rows[index] for index, row in enumerate(big_text(label), 11))
    assert frame.rows[-1].startswith(f" {label} · telemetry on 127.0.0.1:9870 · 0 invalid")


def test_colours_are_the_papers() -> None:
    assert (RED.ansi, BLUE.ansi, GREEN.ansi, PURPLE.ansi, BLACK.ansi) == (1, 4, 2, 5, 0)
    assert RED.css == "rgb(204, 0, 0)"


def test_failsafe_flashes_red_and_yellow_at_two_hertz() -> None:
    state = fresh(status("failsafe"), now=100.0)
    seen = [render(state, 100.0 + step * 0.05, WIDTH, HEIGHT_ROWS).background for step in range(10)]
    assert seen == [RED] * 5 + [YELLOW] * 5
    assert "FAILSAFE" in render(state, 100.3, WIDTH, HEIGHT_ROWS).rows[-1]


def test_goes_stale_at_half_a_second_and_never_shows_the_old_mode() -> None:
    state = fresh(status("operation"), now=100.0)
    assert render(state, 100.0 + STALE_AFTER_S - 0.01, WIDTH, HEIGHT_ROWS).background == RED
    frame = render(state, 100.0 + STALE_AFTER_S, WIDTH, HEIGHT_ROWS)
    assert frame.background == GREY
    assert "last seen 0.5 s ago, mode unknown" in text_of(frame)
    assert "OPERATION" not in text_of(frame)
    assert big_text("OPERATION")[0] not in text_of(frame)
    assert big_text("NO TELEMETRY")[0] in text_of(frame)


def test_before_any_telemetry_it_says_nothing_was_received() -> None:
    frame = render(DisplayState(listen="127.0.0.1:9870"), 5.0, WIDTH, HEIGHT_ROWS)
    assert frame.background == GREY
    assert "nothing received yet, mode unknown" in text_of(frame)


def test_hold_shows_the_gesture_time_left_and_a_progress_bar() -> None:
    held = status("operation", gesture="locking", hold_progress=0.6, hold_remaining_s=1.2)
    text = text_of(render(fresh(held), 100.0, WIDTH, HEIGHT_ROWS))
    assert "Locking in 1.2 s" in text
    assert "█" * 24 + "░" * 16 + "  60%" in text


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"gesture": "exit", "hold_remaining_s": 0.04}, "Exit to idle in 0.0 s"),
        ({"gesture": "spherical"}, "Spherical gesture held"),
        ({"gesture": "wave", "hold_remaining_s": 2.0}, "wave in 2.0 s"),
    ],
)
def test_hold_text_forms(changes: dict[str, Any], expected: str) -> None:
    assert expected in text_of(render(fresh(status(**changes)), 100.0, WIDTH, HEIGHT_ROWS))


def test_faults_are_shown_in_words_and_unknown_ones_as_they_come() -> None:
    faulty = status(faults=("hand_stale", "fc_heartbeat_lost", "new_thing"))
    text = text_of(render(fresh(faulty), 100.0, WIDTH, HEIGHT_ROWS))
    assert "Hand tracking lost" in text
    assert "Flight controller not responding" in text
    assert "new_thing" in text
    assert "hand_stale" not in text


def test_every_fault_word_is_short_enough_for_a_narrow_terminal() -> None:
    assert all(len(words) <= 40 for words in FAULT_WORDS.values())


def test_invalid_datagrams_are_counted_and_keep_the_last_status() -> None:
    state = fresh(status("cartesian"), now=100.0)
    assert state.receive(b"\x81\xa1v\x02", 100.1, ROBOT) is None
    assert state.receive(b"not msgpack \xc1", 100.2, ROBOT) is None
    frame = render(state, 100.3, WIDTH, HEIGHT_ROWS)
    assert frame.background == BLUE
    assert " · 2 invalid (last: telemetry datagram: not one msgpack" in frame.rows[-1]


def test_a_status_of_another_schema_version_is_refused_on_screen_naming_both() -> None:
    state = fresh(status("cartesian"), now=100.0)
    newer = msgpack.unpackb(encode(status("failsafe"))) | {"v": 2}
    assert state.receive(msgpack.packb(newer), 100.1, ROBOT) is None
    frame = render(state, 100.2, 200, HEIGHT_ROWS)
    assert frame.background == BLUE  # still the last status of the version it reads
    assert (
        "(last: telemetry key 'v': schema 2, this reader knows schema 1: not read)"
        in (frame.rows[-1])
    )


@given(st.binary(max_size=200))
@settings(derandomize=True, database=None, deadline=None, max_examples=300)
def test_any_bytes_are_taken_without_crashing(data: bytes) -> None:
    state = DisplayState(listen="x")
    state.receive(data, 1.0, ROBOT)
    assert len(render(state, 1.1, WIDTH, HEIGHT_ROWS).rows) == HEIGHT_ROWS


@given(
    st.integers(1, 300),
    st.integers(1, 100),
    st.sampled_from(MODES),
    st.lists(st.sampled_from(sorted(FAULT_WORDS)), max_size=12),
)
@settings(derandomize=True, database=None, deadline=None, max_examples=300)
def test_frames_fill_any_terminal_exactly(
    width: int, height: int, mode: str, faults: list[str]
) -> None:
    held = status(mode, gesture="locking", hold_progress=0.5, faults=tuple(faults))
    frame = render(fresh(held), 100.0, width, height)
    assert len(frame.rows) == height
    assert all(len(row) == width for row in frame.rows)


@pytest.mark.fuzz
@given(st.text(max_size=30), st.text(max_size=30))
@settings(derandomize=True, database=None, deadline=None, max_examples=300)
def test_telemetry_text_cannot_inject_escapes_or_break_the_layout(gesture: str, fault: str) -> None:
    frame = render(fresh(status(gesture=gesture, faults=(fault,))), 100.0, WIDTH, HEIGHT_ROWS)
    assert all(len(row) == WIDTH and row.isprintable() for row in frame.rows)
    assert not any(unicodedata.east_asian_width(char) in "WF" for char in text_of(frame))


def test_big_terminals_get_bigger_letters_of_one_size_for_every_mode() -> None:
    for mode in ("idle", "operation"):
        frame = render(fresh(status(mode)), 100.0, 240, 60)
        label = MODE_LOOKS[mode].label
        assert big_text(label, 3)[0] in text_of(frame)


def test_narrow_terminals_get_the_label_in_plain_letters() -> None:
    frame = render(fresh(status("spherical")), 100.0, 30, 10)
    assert "SPHERICAL" in [row.strip() for row in frame.rows[:-1]]


def test_ansi_paints_every_row_in_the_frames_colours() -> None:
    frame = Frame(rows=("ab", "cd"), background=BLUE, foreground=BLACK)
    assert to_ansi(frame) == "\x1b[0;1;30;44m\x1b[1;1Hab\x1b[2;1Hcd"


@pytest.mark.parametrize(
    ("text", "expected"),
    [("127.0.0.1:9870", ("127.0.0.1", 9870)), ("[::1]:0", ("::1", 0)), ("h:1", ("h", 1))],
)
def test_listen_addresses(text: str, expected: tuple[str, int]) -> None:
    assert parse_address(text) == expected


@pytest.mark.parametrize("text", ["9870", ":9870", "host:", "host:x", "host:65536"])
def test_bad_listen_addresses(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match="HOST:PORT"):
        parse_address(text)


def test_page_is_self_contained_with_stable_ids() -> None:
    html = page().decode()
    for element in ("mode", "stale", "hold", "bar", "faults", "invalid"):
        assert f'id="{element}"' in html
    assert "http://" not in html and "https://" not in html and " src=" not in html
    config = json.loads(html.split("const CONFIG = ", 1)[1].split(";\n", 1)[0])
    assert config["stale_after_s"] == STALE_AFTER_S
    assert config["stale"]["look"]["schemes"][0]["background"] == GREY.css


def test_the_receiver_names_senders_as_from_spells_them() -> None:
    got: list[tuple[bytes, tuple[str, int]]] = []
    receiver = Receiver(lambda data, sender: got.append((data, sender)))
    receiver.datagram_received(b"a", ("127.0.0.1", 5))
    receiver.datagram_received(b"b", ("::ffff:127.0.0.1", 6, 0, 0))
    receiver.datagram_received(b"c", ("0:0::1", 7, 0, 0))
    assert got == [(b"a", ("127.0.0.1", 5)), (b"b", ("127.0.0.1", 6)), (b"c", ("::1", 7))]
