"""Property tests: random and mutated byte streams never crash a decoder nor yield a corrupt frame."""

from __future__ import annotations

import contextlib

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from twin.control.protocol.crc import crc16_modbus
from twin.control.protocol.messages import ClearFault, Heartbeat, Nak, Ping, ReadJoints, ReadStatus, Stop
from twin.control.protocol.mycobot import MyCobotFrameDecoder
from twin.control.protocol.mycobot import encode_frame as mycobot_frame
from twin.control.protocol.twin_cabinet import MAX_PAYLOAD, START, TwinCabinetProtocol, TwinFrameDecoder, encode_frame
from twin.errors import ProtocolError

SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

frames = st.builds(
    encode_frame,
    st.integers(0, 255),
    st.integers(0, 255),
    st.binary(max_size=64),
)


def _valid(raw: bytes) -> bool:
    return raw[:2] == START and int.from_bytes(raw[-2:], "little") == crc16_modbus(raw[2:-2])


@SETTINGS
@given(st.binary(max_size=2048), st.lists(st.integers(1, 64), max_size=20))
def test_random_bytes_never_crash_and_only_valid_frames_come_out(data, chunks):
    decoder = TwinFrameDecoder()
    out, i = [], 0
    for size in chunks:
        out += decoder.feed(data[i : i + size])
        i += size
    out += decoder.feed(data[i:])
    out += decoder.drain()
    assert all(_valid(f.raw) and len(f.payload) <= MAX_PAYLOAD for f in out)
    assert not decoder.buffer  # drain leaves nothing behind


@SETTINGS
@given(st.lists(st.tuples(st.binary(max_size=40), frames), min_size=1, max_size=8), st.integers(1, 97))
def test_resync_recovers_every_frame_after_garbage(items, chunk):
    stream = b"".join(junk + frame for junk, frame in items)
    decoder = TwinFrameDecoder()
    out = []
    for k in range(0, len(stream), chunk):
        out += decoder.feed(stream[k : k + chunk])
    out += decoder.drain()
    raws = [f.raw for f in out]
    # every sent frame is recovered, in order (extra frames can only be valid ones hidden in garbage)
    it = iter(raws)
    assert all(any(r == frame for r in it) for _, frame in items)
    assert all(_valid(r) for r in raws)


@SETTINGS
@given(frames, st.data())
def test_mutated_frame_is_never_accepted(frame, data):
    kind = data.draw(st.sampled_from(["flip", "drop", "insert", "burst"]))
    pos = data.draw(st.integers(0, len(frame) - 1))
    buf = bytearray(frame)
    if kind == "flip":
        buf[pos] ^= 1 << data.draw(st.integers(0, 7))
    elif kind == "drop":
        del buf[pos]
    elif kind == "insert":
        buf.insert(pos, data.draw(st.integers(0, 255)))
    else:  # a burst of up to 16 bits: CRC-16 detects every such burst
        end = min(len(buf), pos + 2)
        for k in range(pos, end):
            buf[k] ^= data.draw(st.integers(1, 255)) if k == pos else data.draw(st.integers(0, 255))
    mutated = bytes(buf)
    decoder = TwinFrameDecoder()
    out = decoder.feed(mutated) + decoder.drain()
    if mutated != frame:
        # nothing decoded, unless the payload itself carried a complete valid frame
        assert all(f.raw != mutated and _valid(f.raw) and f.raw in frame for f in out)
    # the intact frame after the damaged one is still recovered
    decoder2 = TwinFrameDecoder()
    got = [f.raw for f in decoder2.feed(mutated + frame) + decoder2.drain()]
    assert frame in got


@SETTINGS
@given(st.binary(max_size=1024), st.lists(st.binary(max_size=20), max_size=5))
def test_mycobot_decoder_never_crashes_and_resyncs(junk, datas):
    good = [mycobot_frame(0x20, d) for d in datas]
    decoder = MyCobotFrameDecoder()
    out = decoder.feed(junk) + decoder.drain()
    assert all(f.raw[:2] == b"\xfe\xfe" and f.raw[-1] == 0xFA and f.raw[2] == len(f.raw) - 3 for f in out)
    decoder = MyCobotFrameDecoder()
    got = [f.raw for f in decoder.feed(b"".join(junk[:7] + g for g in good)) + decoder.drain()]
    it = iter(got)
    assert all(any(r == g for r in it) for g in good)


REQUEST_TYPES = [Ping, Heartbeat, ReadJoints, ReadStatus, Stop, ClearFault]


@SETTINGS
@given(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=600), st.integers(0, 3))
def test_any_valid_crc_frame_decodes_to_a_request_or_a_nak(seq, command, payload, version):
    """The cabinet side: a frame whose CRC is right but whose content is anything never raises."""
    proto = TwinCabinetProtocol()
    raw = encode_frame(seq, command, payload[:MAX_PAYLOAD], version=version)
    (frame,) = proto.new_decoder().feed(raw)
    decoded = proto.decode_request(frame)
    assert isinstance(decoded, Nak) or proto.supports(decoded)
    if version != 1:
        assert decoded == Nak(0x07, 1)


@SETTINGS
@given(st.integers(0, 255), st.binary(max_size=200), st.sampled_from(REQUEST_TYPES))
def test_any_reply_payload_is_decoded_or_refused_with_protocol_error(command, payload, request_type):
    """The host side: a reply with any payload gives a reply object or a ProtocolError, nothing else."""
    proto = TwinCabinetProtocol()
    (frame,) = proto.new_decoder().feed(encode_frame(1, command, payload))
    with contextlib.suppress(ProtocolError):
        proto.decode_reply(frame, request_type())
