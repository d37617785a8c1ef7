"""A frame counter that stops advancing: the optoNCDT stream parser counts the repeats and
keeps them out of the newest value, its time and the timing estimate; the emulator can
send them (``repeat_packets``). The rig's tick turns them into DS_NO_DATA: see
tests/test_rig.py (``test_ethernet_faults_trip_the_loop[repeat]``).

The parser tests build byte streams with encode_packet and check exact counts.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from sensor_support import CNT, DIST, PERIOD_NS, RATE_HZ, Parser, compile_stream_kernels, poll_until

from drivers.emulators.ild2300 import Ild2300Emulator
from drivers.ild_stream import (
    LOG_COUNTER,
    PS_LAST_COUNTER,
    PS_NEW,
    PS_REPEAT_RUN,
    FrameLayout,
    StreamReader,
    encode_packet,
)


def frame(layout: FrameLayout, counter: int, value: int | None = None) -> bytes:
    return encode_packet(layout, counter, [1000 + counter if value is None else value])


@pytest.mark.parametrize("layout", [DIST, CNT], ids=["header-counter", "counter-field"])
def test_a_frame_that_repeats_the_counter_is_no_new_value(layout: FrameLayout) -> None:
    p = Parser(layout)
    for k, counter in enumerate((5, 6, 7)):
        p.feed(frame(layout, counter), now_ns=(k + 1) * PERIOD_NS)
    assert (p.ps[PS_NEW], p.ps[PS_REPEAT_RUN], p.newest()[0]) == (3, 0, 1007)
    # The sensor goes on sending counter 7, on time, even with another value: repeats.
    for k in range(3, 6):
        p.feed(frame(layout, 7, value=55), now_ns=(k + 1) * PERIOD_NS)
    s = p.stats
    assert (s["frames"], s["frames_repeated"], s["repeat_run"]) == (6, 3, 3)
    assert (s["lost"], s["counter_resets"], s["last_counter"]) == (0, 0, 7)
    assert p.ps[PS_NEW] == 3  # only the advancing frames are new
    assert p.newest() == (1007, 3 * PERIOD_NS, 0)  # counter 7's, on time
    assert p.counters() == [5, 6, 7, 7, 7, 7]  # the log shows every frame decoded
    # The counter advances again, past the 3 frames the sensor did not send meanwhile.
    p.feed(frame(layout, 11), now_ns=7 * PERIOD_NS)
    s = p.stats
    assert (s["repeat_run"], s["frames_repeated"], s["lost"], s["last_counter"]) == (0, 3, 3, 11)
    assert p.newest() == (
        1011,
        7 * PERIOD_NS,
        0,  # on time: counter 11 was due at 7 periods
    )


@pytest.mark.parametrize("layout", [DIST, CNT], ids=["header-counter", "counter-field"])
def test_a_resent_multi_frame_packet_is_a_repeat_not_a_reset(layout: FrameLayout) -> None:
    p = Parser(layout)
    block = encode_packet(layout, 10, [1, 2, 3])  # counters 10, 11, 12
    p.feed(block, now_ns=PERIOD_NS)
    p.feed(block, now_ns=4 * PERIOD_NS)
    s = p.stats
    assert (s["frames"], s["frames_repeated"], s["repeat_run"]) == (6, 3, 3)
    assert (s["counter_resets"], s["lost"], s["last_counter"]) == (0, 0, 12)
    assert p.newest()[:2] == (3, PERIOD_NS)


def test_a_counter_far_behind_is_still_a_reset() -> None:
    p = Parser(CNT)
    p.feed(encode_packet(CNT, 5000, [1, 2, 3]) + encode_packet(CNT, 4, [4, 5, 6]))
    s = p.stats
    assert (s["counter_resets"], s["frames_repeated"], s["repeat_run"]) == (1, 0, 0)
    assert (p.ps[PS_LAST_COUNTER], p.newest()[0]) == (6, 6)


def test_narrow_counters_advancing_or_wrapping_are_never_repeats() -> None:
    narrow = FrameLayout(("counter", "distance"), counter_bits=2)  # 0, 1, 2, 3, 0, ...
    p = Parser(narrow)
    p.feed(b"".join(encode_packet(narrow, 4 * j, [1, 2, 3, 4]) for j in range(3)))
    p.feed(encode_packet(narrow, 13, [5]))  # counter 1 after 3: one frame (0) lost
    s = p.stats
    assert (s["frames"], s["frames_repeated"], s["lost"], s["counter_resets"]) == (13, 0, 1, 0)
    p.feed(encode_packet(narrow, 13, [6]))  # counter 1 again
    assert p.stats["frames_repeated"] == 1


# -- the emulator's frozen sensor -------------------------------------------------------
@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    compile_stream_kernels(CNT)


@pytest.fixture
def emulator() -> Iterator[Ild2300Emulator]:
    with Ild2300Emulator(layout=CNT, position_nm=lambda t_s: 1_000_000 + round(t_s * 1e6)) as emu:
        yield emu


def test_the_emulator_repeats_its_last_packet_on_time(emulator: Ild2300Emulator) -> None:
    with StreamReader("127.0.0.1", emulator.data_port, CNT, RATE_HZ, log_rows=16384) as reader:
        poll_until(reader, lambda: reader.stats()["frames"] >= 100, "the stream")
        emulator.repeat_packets(40)
        poll_until(reader, lambda: reader.stats()["frames_repeated"] >= 40, "the repeats")
        poll_until(reader, lambda: reader.stats()["repeat_run"] == 0, "an advancing frame")
        stats = reader.stats()
        rows = reader.log_rows()
    assert emulator.packets_repeated == 40
    assert stats["frames_repeated"] == 40 and stats["counter_resets"] == 0
    assert stats["lost"] == 40  # the sensor's counter ran on under the repeats
    steps = np.diff(rows[:, LOG_COUNTER])
    repeats = np.flatnonzero(steps == 0)  # 40 in a row, then the jump past them
    assert repeats.tolist() == list(range(repeats[0], repeats[0] + 40))
    assert steps[repeats[-1] + 1] == 41
    assert np.count_nonzero(steps != 1) == 41
