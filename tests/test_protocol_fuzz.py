"""Property-based fuzz of the streaming decoder (hypothesis): damage never raises, never yields a corrupt
sample, costs only the damaged frames, and the result does not depend on how the stream is chunked.

*Intact* frame, precisely: its wire bytes (COBS body, CRC and its own trailing 0x00) appear unchanged and
contiguous in the damaged stream, and the byte immediately before them is the untouched trailing 0x00 of
the previous frame (or the frame opens the stream). Such a frame must be decoded, whatever the damage
around it (garbage, flipped bits, truncation, insertion, oversize runs).
"""
from __future__ import annotations

from dataclasses import dataclass

from hypothesis import given
from hypothesis import strategies as st

from vimu_mav import protocol as P
from vimu_mav.samples import BoardLog, BoardStatus, ImuConfigStatus, ImuSample, RawCounts

I16 = st.integers(-32768, 32767)
CFG = ImuConfigStatus(7, 0, 0x0D, 0x38, 0x6D, 0x0F, 5, 0, 0, 0, 100)


@dataclass
class Sent:
    kind: str                 # "imu", "status", "log"
    key: tuple                # what the decoder must give back for it
    wire: bytes


@st.composite
def raw_counts(draw) -> RawCounts:
    """Register counts from one blob (cheaper to generate than 20 separate integers)."""
    full = draw(st.booleans())
    v = P.IMU_FULL.unpack(bytes(8) + draw(st.binary(min_size=30, max_size=30)))
    return RawCounts(v[4:7], v[7:10], v[10:13], v[13], v[14], v[15], v[16], v[17:21] if full else None)


@st.composite
def sessions(draw) -> list[Sent]:
    """A valid frame sequence of one board boot: seq +1 per src, t_us rising (no wrap)."""
    n = draw(st.integers(1, 30))
    seq = {k: draw(st.integers(0, 65535)) for k in range(3)}
    seq[P.SRC_BOARD] = draw(st.integers(0, 65535))
    t = 0
    out = []
    for _ in range(n):
        t += draw(st.integers(1, 20_000))
        kind = draw(st.sampled_from(["imu"] * 8 + ["status", "log"]))
        if kind == "imu":
            src = draw(st.integers(0, 2))
            r = draw(raw_counts())
            body = P.encode_imu(src, seq[src], t, r)
            key = (src, seq[src], t, r)
        else:
            src = P.SRC_BOARD
            if kind == "status":
                body = P.encode_status(seq[src], t, 0x0102, 77, [CFG] * draw(st.integers(0, P.MAX_IMUS)))
                key = (seq[src], t)
            else:
                text = draw(st.text(max_size=40))
                body = P.encode_log(seq[src], t, text)
                key = (seq[src], t, text)
        seq[src] = (seq[src] + 1) & 0xFFFF
        out.append(Sent(kind, key, P.frame(body)))
    return out


@st.composite
def damaged(draw) -> tuple[list[Sent], bytes, list[int]]:
    """(frames, damaged stream, indices of the intact frames)."""
    frames = draw(sessions())
    stream = bytearray()
    intact = []
    prev_delim_ok = True           # the byte before the next frame is the untouched previous delimiter
    for i, f in enumerate(frames):
        op = draw(st.sampled_from(["none"] * 5 + ["flip", "truncate", "insert", "replace", "drop", "oversize"]))
        w = bytearray(f.wire)
        if op == "insert":         # garbage between frames, before this one
            stream += draw(st.binary(min_size=1, max_size=80))
            prev_delim_ok = False
        elif op == "oversize":     # a long run without delimiter before this one
            stream += draw(st.binary(min_size=P.MAX_WIRE + 1, max_size=700)).replace(b"\x00", b"\x01")
            prev_delim_ok = False
        elif op == "flip":
            for _ in range(draw(st.integers(1, 3))):
                j = draw(st.integers(0, len(w) - 1))
                w[j] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            w = w[:draw(st.integers(0, len(w) - 1))]
        elif op == "replace":
            w = bytearray(draw(st.binary(min_size=1, max_size=60)))
        elif op == "drop":
            w = bytearray()
        untouched = bytes(w) == f.wire
        if untouched and prev_delim_ok and op in ("none", "flip"):
            intact.append(i)
        stream += w
        if w:
            prev_delim_ok = untouched
        # a dropped frame leaves the byte before the next frame as it was
    return frames, bytes(stream), intact


def key_of(ev) -> tuple:
    if isinstance(ev, ImuSample):
        return ("imu", (ev.imu, ev.seq, ev.t_us, ev.raw))
    if isinstance(ev, BoardStatus):
        return ("status", (ev.seq, ev.t_us))
    assert isinstance(ev, BoardLog)
    return ("log", (ev.seq, ev.t_us, ev.text))


@given(damaged())
def test_damage_costs_only_the_damaged_frames(case):
    frames, stream, intact = case
    events, counters = P.decode_all(stream)
    sent = {(f.kind, f.key) for f in frames}
    got = [key_of(e) for e in events]
    # never a corrupt event: everything decoded was sent, exactly as sent
    assert set(got) <= sent
    # every intact frame is recovered (no seq is repeated or goes back, so none is dropped by the rules)
    got_set = set(got)
    for i in intact:
        assert (frames[i].kind, frames[i].key) in got_set, (i, frames[i])
    # samples come out in wire order
    imu_seq = [k for k in got if k[0] == "imu"]
    order = [(f.kind, f.key) for f in frames if f.kind == "imu"]
    assert imu_seq == [k for k in order if k in set(imu_seq)]
    assert counters.bytes == len(stream)
    # the scaling is the decoder's function of the raw counts
    for e in events:
        if isinstance(e, ImuSample):
            sa = P.acc_scale(e.unit_sel)
            assert e.acc_mps2 == tuple(v * sa for v in e.raw.acc)


@given(damaged(), st.lists(st.integers(1, 300), min_size=1, max_size=20))
def test_chunking_is_invisible(case, sizes):
    _, stream, _ = case
    ref_events, ref_counters = P.decode_all(stream)
    for plan in ([1], sizes):
        d = P.StreamDecoder()
        events = []
        i = k = 0
        while i < len(stream):
            n = plan[k % len(plan)]
            events += d.feed(stream[i:i + n])
            i += n
            k += 1
        assert events == ref_events
        assert d.counters == ref_counters


@given(st.binary(max_size=3000))
def test_random_garbage_never_raises_and_yields_nothing(garbage):
    d = P.StreamDecoder()
    events = d.feed(garbage) + d.feed(b"\x00")
    assert [e for e in events if isinstance(e, ImuSample)] == []
    c = d.counters
    assert c.bytes == len(garbage) + 1
    # every non-empty segment between delimiters is accounted for as exactly one kind of outcome
    segments = [s for s in garbage.split(b"\x00")]
    nonempty = sum(1 for s in segments if s)
    assert c.errors + c.frames_ok == nonempty
    assert c.empty == sum(1 for s in segments if not s)


@given(sessions(), st.binary(min_size=1, max_size=600))
def test_valid_stream_after_garbage_is_fully_recovered(frames, garbage):
    stream = garbage + b"\x00" + b"".join(f.wire for f in frames)
    events, _ = P.decode_all(stream)
    assert [key_of(e) for e in events][-len(frames):] == [(f.kind, f.key) for f in frames]


@given(st.binary(max_size=700))
def test_fast_unstuffing_equals_the_reference_decoder(data):
    """The decoder's in-place COBS path agrees with :func:`cobs_decode` on valid and invalid input."""
    enc = P.cobs_encode(data)
    assert bytes(P._unstuff(enc)) == data
    for seg in data.split(b"\x00"):            # arbitrary zero-free segments, as the splitter gives them
        if not seg:
            continue
        try:
            ref = P.cobs_decode(seg)
        except ValueError:
            ref = None
        try:
            fast = bytes(P._unstuff(seg))
        except ValueError:
            fast = None
        assert fast == ref
