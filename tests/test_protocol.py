"""Wire format and receiver filtering of ``regrasp_mjx.deploy.protocol``.

Property tests: decode is total (any bytes give a Message or a Reason), encode/decode round-trip
every type, and single mutations of valid messages are rejected for the documented reason.
Receiver tests: duplicates, reordering, staleness, wraparound, restarts, and the count identity.
"""

import math
import os
import struct
import subprocess
import sys
import textwrap
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from regrasp_mjx.deploy import protocol as p

LIM = p.WRIST_LIMIT_RAD


def _f(lo: float, hi: float) -> st.SearchStrategy[float]:
  return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


commands = st.builds(p.Command, _f(-LIM, LIM), _f(0.0, 1.0), st.booleans())
feedbacks = st.builds(
  p.Feedback,
  _f(-math.pi, math.pi),
  _f(-p.WRIST_VELOCITY_LIMIT_RAD_S, p.WRIST_VELOCITY_LIMIT_RAD_S),
  _f(0.0, 1.0),
  st.integers(0, int(p.Feedback.FLAGS)).map(p.Fault),
)
gloves = st.builds(p.Glove, _f(-LIM, LIM), _f(0.0, 1.0))
resets = st.builds(
  p.Reset,
  _f(-p.RAIL_LIMIT_MM, p.RAIL_LIMIT_MM),
  st.one_of(st.just(math.nan), _f(-p.RAIL_LIMIT_MM, p.RAIL_LIMIT_MM)),
  st.integers(0, 2**64 - 1),
)
acks = st.builds(
  p.Ack, st.sampled_from(list(p.MsgType)), st.integers(0, 2**32 - 1), st.sampled_from(p.AckStatus)
)
bodies = st.one_of(commands, feedbacks, gloves, resets, acks)
seqs = st.integers(0, 2**32 - 1)
times = _f(-1e9, 1e9)


def _same(a: p.Body, b: p.Body) -> bool:
  if isinstance(a, p.Reset) and isinstance(b, p.Reset):
    return a.same_as(b)
  return a == b


def _with_crc(head_and_payload: bytes) -> bytes:
  return head_and_payload + struct.pack("<I", zlib.crc32(head_and_payload))


def _raw(mtype: int, flags: int, payload: bytes, t_send: float = 1.0, version: int = 1) -> bytes:
  """A message built by hand, so tests can put on the wire what ``encode`` refuses to."""
  assert len(payload) == p.PAYLOAD_SIZE
  return _with_crc(struct.pack("<4sHHIId", b"RGSP", version, mtype, 7, flags, t_send) + payload)


def test_size_and_layout_match_the_document():
  # magic 4 + version 2 + type 2 + seq 4 + flags 4 + t_send 8 = 24; payload 32; crc 4
  assert (p.HEADER.size, p.PAYLOAD_OFFSET, p.CRC_OFFSET, p.SIZE) == (24, 24, 56, 60)
  data = p.encode(p.Command(0.25, 1.0, stop=True), seq=0x01020304, t_send=2.5)
  assert data[:4] == b"RGSP"
  assert data[4:6] == b"\x01\x00"  # version 1, little-endian
  assert data[6:8] == b"\x01\x00"  # COMMAND
  assert data[8:12] == b"\x04\x03\x02\x01"
  assert data[12:16] == b"\x01\x00\x00\x00"  # STOP
  assert struct.unpack_from("<d", data, 16)[0] == 2.5
  assert struct.unpack_from("<dd", data, 24) == (0.25, 1.0)
  assert data[40:56] == bytes(16)  # reserved
  assert struct.unpack_from("<I", data, 56)[0] == zlib.crc32(data[:56])


@given(st.binary(max_size=200))
def test_decode_is_total_on_arbitrary_bytes(data):
  out = p.decode(data)
  assert isinstance(out, p.Message | p.Reason)
  if isinstance(out, p.Reason):
    assert out in p.PARSE_REASONS


@given(st.binary(min_size=p.PAYLOAD_SIZE, max_size=p.PAYLOAD_SIZE), st.integers(0, 7), seqs)
def test_decode_is_total_on_well_framed_garbage(payload, mtype, flags):
  # Valid magic, version and CRC around random payloads, types and flags reach the field checks.
  out = p.decode(_raw(mtype, flags, payload))
  assert isinstance(out, p.Message | p.Reason)
  if isinstance(out, p.Message):
    assert out.body.problem() is None
    assert out.encode() == _raw(mtype, flags, payload)[:24] + out.encode()[24:]


@given(bodies, seqs, times)
def test_round_trip_every_type(body, seq, t_send):
  data = p.encode(body, seq, t_send)
  assert len(data) == p.SIZE
  msg = p.decode(data)
  assert isinstance(msg, p.Message), msg
  assert (msg.seq, msg.t_send, msg.type) == (seq, t_send, body.TYPE)
  assert _same(msg.body, body)
  assert msg.encode() == data


@given(bodies, seqs, times, st.data())
def test_bit_flips_are_rejected_by_position(body, seq, t_send, data):
  raw = bytearray(p.encode(body, seq, t_send))
  bits = data.draw(st.sets(st.integers(0, 8 * p.SIZE - 1), min_size=1, max_size=3))
  for b in bits:
    raw[b // 8] ^= 1 << (b % 8)
  first = min(bits) // 8
  # decode reads magic, then version, then the CRC; the CRC32 catches every error of <= 3 bits
  expected = p.Reason.BAD_MAGIC if first < 4 else p.Reason.BAD_VERSION if first < 6 else None
  out = p.decode(bytes(raw))
  assert out == (expected or p.Reason.BAD_CRC)


@given(bodies, st.integers(0, p.SIZE - 1), st.binary(min_size=1, max_size=64))
def test_truncation_and_extension(body, keep, extra):
  raw = p.encode(body, 1, 1.0)
  assert p.decode(raw[:keep]) == p.Reason.SHORT
  assert p.decode(raw + extra) == p.Reason.LONG


def test_header_rejections():
  good = p.encode(p.Glove(0.1, 0.0), 3, 1.0)
  assert p.decode(b"XXXX" + good[4:]) == p.Reason.BAD_MAGIC
  # another version is recognised before its length, so v2 messages of any size say so
  assert p.decode(_raw(1, 0, bytes(32), version=2)) == p.Reason.BAD_VERSION
  assert p.decode(_raw(1, 0, bytes(32), version=2)[:20]) == p.Reason.BAD_VERSION
  assert p.decode(_raw(0, 0, bytes(32))) == p.Reason.BAD_TYPE
  assert p.decode(_raw(99, 0, bytes(32))) == p.Reason.BAD_TYPE
  assert p.decode(_raw(p.MsgType.GLOVE, 1, bytes(32))) == p.Reason.BAD_FLAGS
  assert p.decode(_raw(p.MsgType.COMMAND, 2, bytes(32))) == p.Reason.BAD_FLAGS
  assert p.decode(_raw(p.MsgType.GLOVE, 0, bytes(32), t_send=math.inf)) == p.Reason.NON_FINITE
  assert p.decode(bytearray(good)) == p.decode(memoryview(good)) == p.decode(good)


@pytest.mark.parametrize(
  ("mtype", "fmt", "fields", "reason"),
  [
    (p.MsgType.COMMAND, "<dd16x", (math.nan, 0.0), "non_finite"),
    (p.MsgType.COMMAND, "<dd16x", (0.0, math.inf), "non_finite"),
    (p.MsgType.COMMAND, "<dd16x", (0.881, 0.0), "out_of_range"),
    (p.MsgType.COMMAND, "<dd16x", (-0.881, 0.0), "out_of_range"),
    (p.MsgType.COMMAND, "<dd16x", (0.0, 1.5), "out_of_range"),
    (p.MsgType.COMMAND, "<dd16x", (0.0, -0.1), "out_of_range"),
    (p.MsgType.COMMAND, "<dd16x", (0.88, 1.0), None),  # the limits themselves are allowed
    (p.MsgType.GLOVE, "<dd16x", (-1.0, 0.0), "out_of_range"),
    (p.MsgType.FEEDBACK, "<ddd8x", (0.0, math.nan, 0.0), "non_finite"),
    (p.MsgType.FEEDBACK, "<ddd8x", (3.2, 0.0, 0.0), "out_of_range"),
    (p.MsgType.FEEDBACK, "<ddd8x", (0.9, 0.0, 0.0), None),  # overshoot is reported, not refused
    (p.MsgType.FEEDBACK, "<ddd8x", (0.0, 51.0, 0.0), "out_of_range"),
    (p.MsgType.FEEDBACK, "<ddd8x", (0.0, 0.0, 1.01), "out_of_range"),
    (p.MsgType.RESET, "<ddQ8x", (math.nan, 0.0, 0), "non_finite"),
    (p.MsgType.RESET, "<ddQ8x", (0.0, math.inf, 0), "non_finite"),
    (p.MsgType.RESET, "<ddQ8x", (0.0, math.nan, 0), None),  # NaN object: leave it as is
    (p.MsgType.RESET, "<ddQ8x", (1001.0, 0.0, 0), "out_of_range"),
    (p.MsgType.ACK, "<HHI24x", (0, 0, 5), "out_of_range"),
    (p.MsgType.ACK, "<HHI24x", (4, 9, 5), "out_of_range"),
    (p.MsgType.ACK, "<HHI24x", (4, 0, 5), None),
  ],
)
def test_payload_checks(mtype, fmt, fields, reason):
  out = p.decode(_raw(mtype, 0, struct.pack(fmt, *fields)))
  if reason is None:
    assert isinstance(out, p.Message)
  else:
    assert out == reason


def test_encode_refuses_what_decode_would_reject():
  with pytest.raises(ValueError, match=r"Command: out_of_range: wrist_target_rad=0.9 not in"):
    p.encode(p.Command(0.9), 0, 0.0)
  with pytest.raises(ValueError, match="non_finite"):
    p.encode(p.Feedback(math.nan), 0, 0.0)
  with pytest.raises(ValueError, match="seed=-1 is not a u64"):
    p.encode(p.Reset(0.0, seed=-1), 0, 0.0)
  with pytest.raises(ValueError, match=r"seq=4294967296 is not a u32"):
    p.encode(p.Glove(0.0), 2**32, 0.0)
  with pytest.raises(ValueError, match="t_send=nan"):
    p.encode(p.Glove(0.0), 0, math.nan)
  with pytest.raises(ValueError, match="flags 0x40 outside 0x1f"):
    p.encode(p.Feedback(0.0, faults=p.Fault(64)), 0, 0.0)


def test_sender_stamps_and_wraps():
  clock = iter([10.0, 10.5, 11.0]).__next__
  s = p.Sender(start_seq=2**32 - 2, clock=clock)
  msgs = [p.decode(s.pack(p.Glove(0.0))) for _ in range(3)]
  assert [(m.seq, m.t_send) for m in msgs] == [(2**32 - 2, 10.0), (2**32 - 1, 10.5), (0, 11.0)]


def test_seq_newer_is_serial_arithmetic():
  assert p.seq_newer(1, 0) and not p.seq_newer(0, 1) and not p.seq_newer(5, 5)
  assert p.seq_newer(0, 2**32 - 1) and p.seq_newer(3, 2**32 - 3)
  assert p.seq_newer(2**31 - 1, 0) and not p.seq_newer(2**31, 0)


# --- Receiver -----------------------------------------------------------------------------------


def _msg(seq: int, t: float, body: p.Body | None = None) -> bytes:
  return p.encode(body or p.Command(0.0), seq, t)


def _check_identity(r: p.Receiver) -> None:
  assert r.counts["received"] == r.counts["accepted"] + r.dropped


def test_receiver_drops_duplicates_and_out_of_order():
  r = p.Receiver(max_age_s=1.0, clock_offset_s=0.0)
  got = [r.accept(_msg(s, 0.01 * s), t_recv=0.01 * s + 0.001) for s in (0, 1, 1, 3, 2, 3, 0, 4)]
  d, o = p.Reason.DUPLICATE, p.Reason.OUT_OF_ORDER
  assert [g if isinstance(g, p.Reason) else g.seq for g in got] == [0, 1, d, 3, o, d, d, 4]
  assert r.counts["accepted"] == 4 and r.counts["duplicate"] == 3 and r.counts["out_of_order"] == 1
  _check_identity(r)


def test_receiver_duplicate_window():
  # Beyond the window, a repeat of an accepted seq can no longer be told from a late message.
  r = p.Receiver(max_age_s=10.0, clock_offset_s=0.0, window=4)
  for s in range(10):
    assert isinstance(r.accept(_msg(s, s * 0.01), t_recv=s * 0.01), p.Message)
  assert r.accept(_msg(6, 0.06), t_recv=0.1) == p.Reason.DUPLICATE
  assert r.accept(_msg(5, 0.05), t_recv=0.1) == p.Reason.OUT_OF_ORDER


def test_receiver_wraparound():
  r = p.Receiver(max_age_s=1.0, clock_offset_s=0.0)
  top = 2**32 - 1
  stamps = {}
  for i, s in enumerate([top - 2, top - 1, top, 0, 1]):
    stamps[s] = 0.01 * i
    assert isinstance(r.accept(_msg(s, stamps[s]), t_recv=0.1), p.Message)
  # repeats and stragglers carry their original timestamps
  assert r.accept(_msg(top, stamps[top]), t_recv=0.1) == p.Reason.DUPLICATE
  assert r.accept(_msg(0, stamps[0]), t_recv=0.1) == p.Reason.DUPLICATE
  assert r.accept(_msg(top - 5, -1.0), t_recv=0.1) == p.Reason.OUT_OF_ORDER
  assert isinstance(r.accept(_msg(2, 0.05), t_recv=0.1), p.Message)
  assert r.newest_seq == 2 and r.counts["restart"] == 0
  _check_identity(r)


def test_receiver_detects_sender_restart():
  r = p.Receiver(max_age_s=1.0, clock_offset_s=0.0)
  for s in range(100, 105):
    r.accept(_msg(s, s * 0.01), t_recv=s * 0.01)
  # a restarted sender starts at seq 0 again, with a later timestamp: resynchronise
  assert isinstance(r.accept(_msg(0, 2.0), t_recv=2.0), p.Message)
  assert r.counts["restart"] == 1 and r.newest_seq == 0
  # a late datagram of the old run has an old timestamp: not a restart, just out of order
  assert r.accept(_msg(104, 1.04), t_recv=2.01) == p.Reason.OUT_OF_ORDER
  _check_identity(r)


def test_receiver_stale_with_known_offset():
  r = p.Receiver(max_age_s=0.05, clock_offset_s=100.0)  # receiver clock = sender clock + 100
  assert isinstance(r.accept(_msg(0, 1.0), t_recv=101.04), p.Message)
  assert r.accept(_msg(1, 1.1), t_recv=101.16) == p.Reason.STALE  # 60 ms old
  assert isinstance(r.accept(_msg(2, 1.2), t_recv=101.21), p.Message)
  # a stale drop does not advance the sequence: seq 1 was never accepted
  assert r.newest_seq == 2
  _check_identity(r)


def test_receiver_drops_messages_from_the_future_with_a_known_offset():
  # One well-formed datagram stamped 11 days ahead (a sender clock that stepped, a corrupt
  # stamp): accepted, it would stay the newest and lock every later message out as out of order.
  r = p.Receiver(max_age_s=0.05, clock_offset_s=100.0)
  assert isinstance(r.accept(_msg(0, 1.0), t_recv=101.01), p.Message)
  assert r.accept(_msg(1, 1.0 + 1e6), t_recv=101.02) == p.Reason.FUTURE
  # its seq looks like a restart's (not newer, t_send newer): dropped all the same
  assert r.accept(_msg(0, 1.0 + 1e6), t_recv=101.02) == p.Reason.FUTURE
  # within max_age_s ahead (a clock a few ms off) it is taken; the stream goes on
  assert isinstance(r.accept(_msg(2, 1.07), t_recv=101.03), p.Message)
  assert isinstance(r.accept(_msg(3, 1.08), t_recv=101.085), p.Message)
  assert r.counts["future"] == 2 and r.newest_seq == 3 and r.counts["restart"] == 0
  _check_identity(r)


def test_receiver_estimates_offset_from_the_fastest_message():
  r = p.Receiver(max_age_s=0.05, drift=0.0)
  # true offset 500 s; latencies 30 ms, then 2 ms (the estimate tightens), then 40 and 60 ms
  assert isinstance(r.accept(_msg(0, 1.0), t_recv=501.030), p.Message)
  assert r.offset_s == pytest.approx(500.030)
  assert isinstance(r.accept(_msg(1, 1.1), t_recv=501.102), p.Message)
  assert r.offset_s == pytest.approx(500.002)
  assert isinstance(r.accept(_msg(2, 1.2), t_recv=501.240), p.Message)  # 38 ms over the best
  assert r.accept(_msg(3, 1.3), t_recv=501.360) == p.Reason.STALE  # 58 ms over the best
  assert r.offset_s == pytest.approx(500.002)


def test_receiver_offset_follows_slow_drift():
  # the sender's clock runs 50 ppm slow: without the upward leak every message would turn stale
  r = p.Receiver(max_age_s=0.01, drift=1e-4)
  accepted = 0
  for i in range(2000):
    t_recv = i * 1.0  # one message a second for 2000 s: 0.1 s of drift in total
    t_send = t_recv * (1 - 50e-6) - 3.0
    accepted += isinstance(r.accept(_msg(i, t_send), t_recv=t_recv + 0.001), p.Message)
  assert accepted == 2000


def test_receiver_type_filter_and_parse_counts():
  r = p.Receiver(types=[p.MsgType.FEEDBACK], clock_offset_s=0.0)
  assert r.accept(_msg(0, 0.0), t_recv=0.0) == p.Reason.UNEXPECTED_TYPE
  assert isinstance(r.accept(_msg(1, 0.0, p.Feedback(0.1)), t_recv=0.0), p.Message)
  assert r.accept(b"junk", t_recv=0.0) == p.Reason.SHORT
  assert r.accept(_msg(2, 0.0)[:-1] + b"\0", t_recv=0.0) == p.Reason.BAD_CRC
  assert r.counts["unexpected_type"] == r.counts["short"] == r.counts["bad_crc"] == 1
  _check_identity(r)


@settings(max_examples=200)
@given(st.lists(st.tuples(st.integers(0, 40), st.integers(0, 3)), max_size=60))
def test_receiver_never_accepts_old_or_repeated(ops):
  # Messages are (seq, delivery delay) from one sender whose t_send grows with seq; whatever the
  # delivery order, the accepted seqs strictly increase and the counts add up.
  r = p.Receiver(max_age_s=100.0, clock_offset_s=0.0)
  accepted = []
  for i, (seq, _) in enumerate(sorted(ops, key=lambda o: o[1])):
    out = r.accept(_msg(seq, seq * 0.01), t_recv=1.0 + i * 1e-3)
    if isinstance(out, p.Message):
      accepted.append(out.seq)
  assert accepted == sorted(set(accepted))
  _check_identity(r)


def test_atheris_fuzz_decode(tmp_path):
  """A bounded coverage-guided fuzz of decode and Receiver.accept (skipped without atheris)."""
  pytest.importorskip("atheris")
  script = tmp_path / "fuzz.py"
  script.write_text(
    textwrap.dedent(
      r"""
      import sys
      import zlib
      import atheris
      with atheris.instrument_imports():
        from regrasp_mjx.deploy import protocol
      r = protocol.Receiver(clock=lambda: 0.0)
      def one(data):
        # Inputs starting with 0x01 get a valid frame (magic, version, CRC) around the fuzzed
        # bytes, so the fuzzer also reaches the type, flag and field checks behind the CRC.
        if data[:1] == b"\x01":
          n = protocol.CRC_OFFSET
          body = (b"RGSP\x01\x00" + data[1:])[:n].ljust(n, b"\0")
          data = body + zlib.crc32(body).to_bytes(4, "little")
        out = protocol.decode(data)
        assert isinstance(out, (protocol.Message, protocol.Reason)), out
        if isinstance(out, protocol.Message):
          out.encode()  # whatever decode accepts, encode must accept too
        r.accept(data)
      atheris.Setup(sys.argv, one)
      atheris.Fuzz()
      """
    )
  )
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = dict(os.environ, PYTHONPATH=root)
  res = subprocess.run(
    [
      sys.executable,
      str(script),
      "-runs=50000",
      "-max_total_time=10",
      "-max_len=128",
      "-seed=1",
      "-rss_limit_mb=4096",
    ],
    env=env,
    capture_output=True,
    timeout=60,
    cwd=tmp_path,
  )
  assert res.returncode == 0, res.stderr.decode()[-2000:]
