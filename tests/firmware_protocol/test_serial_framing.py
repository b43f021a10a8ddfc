"""Byte-stream framing (PROTOCOL.md §9): CRC, COBS, Deframer resync, fuzzing.

Expected values come from hand-worked COBS encodings, the CRC catalogue's
check value, :func:`binascii.crc_hqx` (an independent C implementation of the
same CRC) and a deliberately naive reference deframer written below.
"""

from __future__ import annotations

import binascii
import logging
import random
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol import messages as m
from firmware_protocol import serial_framing as sf
from tests.firmware_protocol.test_properties import message_strategy

# --- an independent reference implementation -----------------------------------


def ref_crc(data: bytes) -> int:
    """Bitwise CRC-16/CCITT-FALSE straight from its definition (no table)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def ref_cobs_encode(raw: bytes) -> bytes:
    """Textbook COBS: a code byte = distance to the next zero (or the end)."""
    out = bytearray([0])
    code_at = 0
    for byte in raw:
        if byte == 0:
            out[code_at] = len(out) - code_at
            code_at = len(out)
            out.append(0)
        else:
            out.append(byte)
    out[code_at] = len(out) - code_at
    return bytes(out)


def ref_cobs_decode(enc: bytes) -> bytes | None:
    out = bytearray()
    i = 0
    while i < len(enc):
        code = enc[i]
        if code == 0 or i + code > len(enc):
            return None
        out.extend(enc[i + 1 : i + code])
        i += code
        if i < len(enc) and code < 0xFF:
            out.append(0)
    return bytes(out)


def ref_frame(arb_id: int, data: bytes) -> bytes:
    raw = arb_id.to_bytes(2, "little") + bytes([len(data)]) + data
    return ref_cobs_encode(raw + ref_crc(raw).to_bytes(2, "little")) + b"\x00"


def ref_deframe(stream: bytes) -> tuple[list[tuple[int, bytes]], dict[str, int], int]:
    """The spec applied to a whole stream at once: (frames, counters, buffered)."""
    *segments, tail = stream.split(b"\x00")
    frames: list[tuple[int, bytes]] = []
    count = dict.fromkeys(("crc", "cobs", "oversize", "malformed", "dropped"), 0)

    def bad(kind: str, seg: bytes) -> None:
        count[kind] += 1
        count["dropped"] += len(seg)

    for seg in segments:
        if not seg:
            continue
        if len(seg) > 14:
            bad("oversize", seg)
            continue
        raw = ref_cobs_decode(seg)
        if raw is None:
            bad("cobs", seg)
        elif len(raw) < 5:
            bad("malformed", seg)
        elif ref_crc(raw[:-2]) != int.from_bytes(raw[-2:], "little"):
            bad("crc", seg)
        elif raw[2] != len(raw) - 5 or int.from_bytes(raw[:2], "little") > 0x7FF:
            bad("malformed", seg)
        else:
            frames.append((int.from_bytes(raw[:2], "little"), raw[3:-2]))
    buffered = len(tail)
    if len(tail) > 14:  # an unterminated run already known to be too long
        bad("oversize", tail)
        buffered = 0
    return frames, count, buffered


def stats_dict(stats: sf.DeframerStats) -> dict[str, int]:
    return {
        "crc": stats.crc_errors,
        "cobs": stats.cobs_errors,
        "oversize": stats.oversize,
        "malformed": stats.malformed,
        "dropped": stats.bytes_dropped,
    }


def quiet() -> sf.Deframer:
    return sf.Deframer("test", log_first=0, log_every=1 << 40)


# One message of every type, with fields chosen to put zeros and 0xFF in the payload.
SAMPLE_MESSAGES: list[m.Message] = [
    m.EStop(0),
    m.Sync(0x0100),
    m.FaultEvent(3, m.FaultCode.DRIVE, 0xFFFF_FFFF),
    m.AxisFeedback(0, -1, 0, m.StatusFlags.ENABLED, m.FaultCode.NONE),
    m.AxisFeedback(3, 0, 0xFFFF, m.StatusFlags(0x3F), m.FaultCode.REBOOT),
    m.FeedbackTime(65535, 0, 255, m.CardState.FAULT),
    m.Command(7, 1, m.CommandMode.VELOCITY, -(2**31)),
    m.Hello(1, 0),
    m.HelloReply(1, 0, 0, 0, 0, 4, 0),
    m.AxisEnable(0xF, 1),
    m.ClearFault(0),
    m.SetWatchdog(60_000),
    m.Ack(0x22, m.AckResult.FAULT_ACTIVE, 0x000F),
    m.Homing(0x1, 1),
    m.HostHeartbeat(0),
    m.CardHeartbeat(255, m.CardState.RUNNING, 0, 9),
]
SAMPLE_FRAMES: list[tuple[int, bytes]] = [
    fp.encode(msg, 1 + i % 15) for i, msg in enumerate(SAMPLE_MESSAGES)
]


# --- CRC -----------------------------------------------------------------------


def test_crc_check_value() -> None:
    # CRC catalogue: CRC-16/CCITT-FALSE ("CRC-16/IBM-3740") check = 0x29B1
    assert sf.crc16_ccitt_false(b"123456789") == 0x29B1 == sf.CRC16_CHECK
    assert ref_crc(b"123456789") == 0x29B1
    assert sf.crc16_ccitt_false(b"") == 0xFFFF  # init, no final XOR


def test_crc_matches_independent_implementations() -> None:
    rng = random.Random(1)
    for n in range(40):
        data = rng.randbytes(n)
        assert sf.crc16_ccitt_false(data) == binascii.crc_hqx(data, 0xFFFF) == ref_crc(data)
    # continuing a computation equals computing over the concatenation
    assert sf.crc16_ccitt_false(b"6789", sf.crc16_ccitt_false(b"12345")) == 0x29B1


def _table_crc(data: bytes, crc: int = 0xFFFF) -> int:
    """The table loop serial_framing used before binascii.crc_hqx (the C side's way)."""
    table = []
    for byte in range(256):
        c = byte << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    for byte in data:
        crc = ((crc & 0xFF) << 8) ^ table[(crc >> 8) ^ byte]
    return crc


def test_crc_agrees_with_the_table_loop_on_5000_frames() -> None:
    """Unstuffed frames as the framing hashes them (id, dlc, data), every DLC."""
    rng = random.Random(22)
    for _ in range(5000):
        dlc = rng.randrange(9)
        raw = rng.randrange(0x800).to_bytes(2, "little") + bytes([dlc]) + rng.randbytes(dlc)
        assert sf.crc16_ccitt_false(raw) == _table_crc(raw) == ref_crc(raw)
    assert _table_crc(b"123456789") == sf.crc16_ccitt_false(b"123456789") == 0x29B1


@settings(max_examples=300, deadline=None)
@given(msg=message_strategy, node=st.integers(1, 15), init=st.integers(0, 0xFFFF))
def test_crc_of_every_message_frame_agrees_with_the_table_loop(
    msg: Any, node: int, init: int
) -> None:
    arb_id, data = fp.encode(msg, node)
    raw = arb_id.to_bytes(2, "little") + bytes([len(data)]) + data
    for view in (raw, bytearray(raw), memoryview(raw)):
        assert sf.crc16_ccitt_false(view, init) == _table_crc(raw, init)


# --- encoding by hand ------------------------------------------------------------


def test_sync_frame_worked_by_hand() -> None:
    # Sync(seq=5) to node 1: id 0x021 -> raw 21 00 | 02 | 05 00 | CRC lo hi.
    crc = binascii.crc_hqx(bytes([0x21, 0x00, 0x02, 0x05, 0x00]), 0xFFFF)
    lo, hi = crc & 0xFF, crc >> 8
    assert lo and hi  # otherwise the hand encoding below would need more blocks
    # COBS: zero-free runs [21] [02 05] [lo hi] -> codes 2, 3, 3.
    expected = bytes([0x02, 0x21, 0x03, 0x02, 0x05, 0x03, lo, hi, 0x00])
    assert sf.encode_frame(*fp.encode(m.Sync(seq=5), node_id=1)) == expected
    assert sf.encode_message(m.Sync(seq=5), 1) == expected
    assert sf.decode_frame(expected) == (0x021, b"\x05\x00")


def test_estop_frame_worked_by_hand() -> None:
    # EStop(0) to node 1: raw 11 00 | 01 | 00 | CRC; runs [11] [01] [lo hi]
    crc = binascii.crc_hqx(bytes([0x11, 0x00, 0x01, 0x00]), 0xFFFF)
    lo, hi = crc & 0xFF, crc >> 8
    assert lo and hi
    expected = bytes([0x02, 0x11, 0x02, 0x01, 0x03, lo, hi, 0x00])
    assert sf.encode_message(m.EStop(0), 1) == expected


def test_consecutive_zeros_worked_by_hand() -> None:
    # Sync(0) to node 1: raw 21 00 | 02 | 00 00 | CRC; runs [21] [02] [] [lo hi]
    crc = binascii.crc_hqx(bytes([0x21, 0x00, 0x02, 0x00, 0x00]), 0xFFFF)
    lo, hi = crc & 0xFF, crc >> 8
    assert lo and hi
    expected = bytes([0x02, 0x21, 0x02, 0x02, 0x01, 0x03, lo, hi, 0x00])
    assert sf.encode_message(m.Sync(0), 1) == expected
    assert sf.decode_frame(expected) == (0x021, b"\x00\x00")


@pytest.mark.parametrize("dlc", range(9))
def test_wire_size_is_dlc_plus_7(dlc: int) -> None:
    # 2 id + 1 dlc + dlc data + 2 CRC = dlc + 5; COBS +1 (under 254 bytes); delimiter +1.
    for data in (bytes(dlc), bytes(range(1, dlc + 1)), b"\xff" * dlc):
        frame = sf.encode_frame(0x7FF, data)
        assert len(frame) == dlc + 7 == sf.wire_size(dlc)
        assert frame.index(0) == len(frame) - 1  # the only zero is the delimiter
        assert frame == ref_frame(0x7FF, data)
    assert sf.MAX_WIRE_SIZE == 15 and sf.MAX_ENCODED_SIZE == 14 and sf.MAX_RAW_SIZE == 13


@pytest.mark.parametrize(
    ("arb_id", "data"),
    [
        (-1, b""),
        (0x800, b""),
        ("0x21", b""),
        (1.0, b""),
        (0x21, bytes(9)),
        (0x21, "ab"),
        (0x21, [1]),
    ],
)
def test_encode_frame_rejects_bad_input(arb_id: Any, data: Any) -> None:
    with pytest.raises(fp.ProtocolError):
        sf.encode_frame(arb_id, data)


def test_wire_size_rejects_bad_dlc() -> None:
    for dlc in (-1, 9, 2.0):
        with pytest.raises(fp.ProtocolError):
            sf.wire_size(dlc)  # type: ignore[arg-type]


# --- round trips -------------------------------------------------------------------


def test_round_trip_of_every_message_type() -> None:
    assert {type(msg) for msg in SAMPLE_MESSAGES} == set(m.MESSAGE_TYPES)
    stream = b"".join(sf.encode_frame(a, d) for a, d in SAMPLE_FRAMES)
    deframer = quiet()
    frames = deframer.feed(stream)
    assert frames == SAMPLE_FRAMES
    decoded = [fp.decode(a, d)[1] for a, d in frames]
    assert decoded == SAMPLE_MESSAGES
    assert deframer.stats.frames == len(SAMPLE_MESSAGES)
    assert deframer.stats.errors == 0 and deframer.buffered == 0


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(msg=message_strategy, node=st.integers(1, 15))
def test_round_trip_property(msg: m.Message, node: int) -> None:
    arb_id, data = fp.encode(msg, node)
    frame = sf.encode_frame(arb_id, data)
    assert frame == ref_frame(arb_id, data)
    assert quiet().feed(frame) == [(arb_id, data)]
    assert fp.decode(*sf.decode_frame(frame)) == (node, msg)


def test_decode_frame_with_and_without_delimiter() -> None:
    frame = sf.encode_frame(0x141, bytes(8))
    assert sf.decode_frame(frame) == sf.decode_frame(frame[:-1]) == (0x141, bytes(8))
    assert sf.decode_frame(bytearray(frame)) == (0x141, bytes(8))


# --- chunking ----------------------------------------------------------------------


def test_frames_split_at_every_boundary() -> None:
    stream = b"".join(sf.encode_frame(a, d) for a, d in SAMPLE_FRAMES)
    for cut in range(len(stream) + 1):
        deframer = quiet()
        got = deframer.feed(stream[:cut]) + deframer.feed(stream[cut:])
        assert got == SAMPLE_FRAMES, cut
    deframer = quiet()
    got = []
    for i in range(len(stream)):
        got += deframer.feed(stream[i : i + 1])
        assert deframer.buffered <= sf.MAX_ENCODED_SIZE
    assert got == SAMPLE_FRAMES


def test_random_chunks_and_buffer_types() -> None:
    stream = b"".join(sf.encode_frame(a, d) for a, d in SAMPLE_FRAMES) * 3
    rng = random.Random(7)
    for _ in range(200):
        deframer = quiet()
        got: list[tuple[int, bytes]] = []
        i = 0
        while i < len(stream):
            j = i + rng.randint(0, 20)
            piece = stream[i:j]
            kind = rng.randrange(3)
            chunk: bytes | bytearray | memoryview = (
                piece if kind == 0 else bytearray(piece) if kind == 1 else memoryview(piece)
            )
            got += deframer.feed(chunk)
            i = j
        assert got == SAMPLE_FRAMES * 3


# --- resynchronisation and errors ---------------------------------------------------


def test_garbage_before_and_between_frames_resynchronises() -> None:
    f1, f2, f3 = (sf.encode_frame(a, d) for a, d in SAMPLE_FRAMES[:3])
    garbage = bytes(range(1, 40))  # no zero: one segment, longer than a frame
    stream = garbage + b"\x00" + f1 + b"\x13\x37\x00" + f2 + b"\x00\x00" + f3
    deframer = quiet()
    assert deframer.feed(stream) == SAMPLE_FRAMES[:3]
    s = deframer.stats
    assert s.oversize == 1  # the 39 garbage bytes
    assert s.cobs_errors == 1  # 0x13 = 19 points past the end of "13 37"
    assert s.errors == 2
    assert s.bytes_dropped == 39 + 2
    assert s.frames == 3


def test_unterminated_garbage_costs_exactly_the_next_frame() -> None:
    # PROTOCOL.md §9: bytes up to the next 0x00 are one segment, so garbage
    # glued to the front of a frame ruins that frame only.
    f1, f2 = (sf.encode_frame(a, d) for a, d in SAMPLE_FRAMES[5:7])
    deframer = quiet()
    assert deframer.feed(b"\x01\x02" + f1 + f2) == [SAMPLE_FRAMES[6]]
    assert deframer.stats.errors == 1
    # a lone leading delimiter (what a sender does after opening) protects it
    deframer = quiet()
    assert deframer.feed(b"\x01\x02" + b"\x00" + f1 + f2) == SAMPLE_FRAMES[5:7]


def test_corrupted_payload_byte_is_a_crc_error_and_the_next_frame_survives() -> None:
    frame = bytearray(sf.encode_message(m.Sync(seq=5), 1))
    assert frame[4] == 0x05  # the seq byte (see the worked example)
    frame[4] = 0x06
    good = sf.encode_message(m.Sync(seq=6), 1)
    deframer = quiet()
    assert deframer.feed(bytes(frame) + good) == [fp.encode(m.Sync(seq=6), 1)]
    assert deframer.stats.crc_errors == 1
    assert deframer.stats.errors == 1


def test_every_single_bit_error_is_caught_and_the_next_frame_survives() -> None:
    for arb_id, data in SAMPLE_FRAMES:
        frame = sf.encode_frame(arb_id, data)
        good = sf.encode_frame(0x101, bytes(range(1, 9)))
        for pos in range(len(frame) - 1):  # every byte but the delimiter
            for bit in range(8):
                bad = bytearray(frame)
                bad[pos] ^= 1 << bit
                deframer = quiet()
                got = deframer.feed(bytes(bad) + good)
                assert got == [(0x101, bytes(range(1, 9)))], (arb_id, pos, bit)
                assert deframer.stats.errors >= 1


def test_malformed_but_crc_valid_frames_are_counted() -> None:
    def framed(raw: bytes) -> bytes:
        return ref_cobs_encode(raw + ref_crc(raw).to_bytes(2, "little")) + b"\x00"

    cases = [
        framed(bytes([0x21, 0x00, 0x03, 0x05, 0x00])),  # dlc 3 but 2 data bytes
        framed(bytes([0x00, 0x08, 0x00])),  # id 0x800 is not 11 bits
        ref_cobs_encode(b"\x21\x00") + b"\x00",  # shorter than header + CRC
    ]
    for stream in cases:
        deframer = quiet()
        assert deframer.feed(stream) == []
        assert deframer.stats.malformed == 1 and deframer.stats.errors == 1
        with pytest.raises(fp.ProtocolError, match="malformed"):
            sf.decode_frame(stream)


def test_decode_frame_raises_protocol_error_only() -> None:
    good = sf.encode_frame(0x021, b"\x05\x00")
    bad_crc = bytearray(good)
    bad_crc[4] ^= 0x01
    for frame, match in [
        (b"", "empty"),
        (b"\x00", "empty"),
        (good + good, "inside"),
        (b"\x05\x01\x00", "COBS"),
        (bytes(bad_crc), "CRC"),
        (b"\x01" * 20, "oversize"),
    ]:
        with pytest.raises(fp.ProtocolError, match=match):
            sf.decode_frame(frame)
    with pytest.raises(fp.ProtocolError):
        sf.decode_frame("021")  # type: ignore[arg-type]


def test_idle_delimiters_are_not_errors() -> None:
    deframer = quiet()
    assert deframer.feed(b"\x00" * 50) == []
    assert deframer.stats == sf.DeframerStats()


def test_endless_garbage_keeps_the_buffer_bounded() -> None:
    deframer = quiet()
    rng = random.Random(3)
    total = 0
    for _ in range(1000):
        chunk = bytes(b or 1 for b in rng.randbytes(rng.randint(0, 1000)))  # never 0x00
        total += len(chunk)
        assert deframer.feed(chunk) == []
        assert deframer.buffered <= sf.MAX_ENCODED_SIZE
    s = deframer.stats
    assert s.oversize == 1  # one endless segment, counted once
    assert s.bytes_dropped == total
    # the next delimiter ends the discarded run and decoding resumes
    frame = sf.encode_frame(*SAMPLE_FRAMES[0])
    assert deframer.feed(b"\x55\x00" + frame) == [SAMPLE_FRAMES[0]]
    assert deframer.stats.bytes_dropped == total + 1
    assert deframer.stats.errors == 1


def test_oversize_across_chunks_then_resync() -> None:
    deframer = quiet()
    assert deframer.feed(b"\x01" * 10) == []
    assert deframer.buffered == 10
    assert deframer.feed(b"\x01" * 5) == []  # 15 > 14: dropped and counted now
    assert deframer.buffered == 0 and deframer.stats.oversize == 1
    frame = sf.encode_frame(*SAMPLE_FRAMES[1])
    assert deframer.feed(b"\x01\x01\x00" + frame) == [SAMPLE_FRAMES[1]]
    assert deframer.stats.oversize == 1
    assert deframer.stats.bytes_dropped == 17


def test_reset_drops_a_partial_frame() -> None:
    deframer = quiet()
    frame = sf.encode_frame(*SAMPLE_FRAMES[2])
    deframer.feed(frame[:5])
    deframer.reset()
    assert deframer.buffered == 0
    assert deframer.feed(frame) == [SAMPLE_FRAMES[2]]


@pytest.mark.parametrize("chunk", ["abc", 5, None, [0, 1], b"x".decode()])
def test_feed_rejects_non_bytes(chunk: Any) -> None:
    with pytest.raises(fp.ProtocolError, match="expects bytes"):
        sf.Deframer().feed(chunk)


def test_deframer_rejects_bad_log_settings() -> None:
    with pytest.raises(fp.ProtocolError):
        sf.Deframer(log_first=-1)
    with pytest.raises(fp.ProtocolError):
        sf.Deframer(log_every=0)


def test_error_logging_is_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    deframer = sf.Deframer("ttyTEST", log_first=3, log_every=100)
    bad = b"\x05\x01\x00"  # one COBS error each
    with caplog.at_level(logging.WARNING, logger="firmware_protocol.serial_framing"):
        deframer.feed(bad * 250)
    assert deframer.stats.cobs_errors == 250
    # errors 1, 2, 3, then 100 and 200
    assert len(caplog.records) == 5
    assert all("ttyTEST" in r.getMessage() for r in caplog.records)
    assert "further errors logged every 100" in caplog.records[2].getMessage()
    assert "250" not in caplog.records[-1].getMessage()


# --- fuzzing -------------------------------------------------------------------------

POOL = [sf.encode_frame(a, d) for a, d in SAMPLE_FRAMES]


def _random_stream(rng: random.Random) -> bytes:
    parts: list[bytes] = []
    for _ in range(rng.randint(0, 4)):
        kind = rng.randrange(6)
        if kind == 0:
            parts.append(rng.choice(POOL))
        elif kind == 1:  # a frame with one byte replaced
            hit = bytearray(rng.choice(POOL))
            hit[rng.randrange(len(hit))] = rng.randrange(256)
            parts.append(bytes(hit))
        elif kind == 2:  # a truncated frame
            frame = rng.choice(POOL)
            parts.append(frame[: rng.randrange(len(frame))])
        elif kind == 3:
            parts.append(b"\x00" * rng.randint(1, 2))
        elif kind == 4:  # uniform noise: zeros are rare
            parts.append(rng.randbytes(rng.randint(1, 30)))
        else:  # COBS-looking noise: small code bytes and many zeros
            parts.append(bytes(rng.choice((0, 1, 2, 3, 5, 13, 14, 0xFF)) for _ in range(8)))
    return b"".join(parts)


def _check_stream(stream: bytes, cuts: list[int]) -> sf.DeframerStats:
    """Feed ``stream`` cut at ``cuts``; it must match the reference exactly."""
    deframer = quiet()
    got: list[tuple[int, bytes]] = []
    start = 0
    for cut in [*cuts, len(stream)]:
        got += deframer.feed(stream[start:cut])
        start = cut
        assert 0 <= deframer.buffered <= sf.MAX_ENCODED_SIZE
    frames, count, buffered = ref_deframe(stream)
    assert got == frames
    assert stats_dict(deframer.stats) == count
    assert deframer.stats.frames == len(frames)
    assert deframer.buffered == buffered
    return deframer.stats


def test_fuzz_100k_random_streams() -> None:
    rng = random.Random(20240604)
    n_frames = n_errors = total_bytes = 0
    for _ in range(100_000):
        stream = _random_stream(rng)
        cuts = sorted(rng.randint(0, len(stream)) for _ in range(rng.randint(0, 4)))
        stats = _check_stream(stream, cuts)
        n_frames += stats.frames
        n_errors += stats.errors
        total_bytes += len(stream)
    # the generator must exercise both the good and the bad paths
    assert n_frames > 20_000 and n_errors > 20_000
    assert total_bytes > 1_000_000


CHUNK_ELEMENTS = st.one_of(
    st.binary(max_size=40),
    st.sampled_from(POOL),
    st.sampled_from(POOL).flatmap(lambda f: st.integers(0, len(f)).map(lambda n: f[:n])),
    st.just(b"\x00"),
)


@settings(
    max_examples=400,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    pieces=st.lists(CHUNK_ELEMENTS, max_size=12),
    cut_seeds=st.lists(st.integers(0, 10**6), max_size=6),
)
def test_hypothesis_streams_match_reference(pieces: list[bytes], cut_seeds: list[int]) -> None:
    stream = b"".join(pieces)
    cuts = sorted(s % (len(stream) + 1) for s in cut_seeds)
    _check_stream(stream, cuts)


def test_byte_rate_at_200_hz() -> None:
    # PROTOCOL.md §9.6 by hand: dlc + 7 bytes per frame, 10 bits per byte.
    def size(msg: m.Message) -> int:
        return len(sf.encode_message(msg, 1))

    h2c = size(m.Sync(0)) + size(m.Command(0, 0, m.CommandMode.ACCELERATION, 0))
    c2h = sum(size(m.AxisFeedback(a, 0, 0, m.StatusFlags(0), m.FaultCode.NONE)) for a in range(4))
    c2h += size(m.FeedbackTime(0, 0, 0, m.CardState.READY))
    assert (h2c, c2h) == (9 + 15, 4 * 15 + 15) == (24, 75)
    hb_h2c = size(m.HostHeartbeat(0))
    hb_c2h = size(m.CardHeartbeat(0, m.CardState.READY, 0, 0))
    assert (hb_h2c, hb_c2h) == (8, 11)
    c2h_bps = 10 * (200 * c2h + 10 * hb_c2h)
    h2c_bps = 10 * (200 * h2c + 10 * hb_h2c)
    assert (c2h_bps, h2c_bps) == (151_100, 48_800)
    assert c2h_bps / sf.DEFAULT_BAUD == pytest.approx(0.1511)
    assert c2h_bps > 115_200  # 115 200 baud cannot carry 200 Hz
