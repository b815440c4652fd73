"""Wire format of the controller/robot UDP link: fixed-size messages, decode, receiver filtering.

Every message is ``SIZE`` (60) bytes, little-endian, ``struct``-packed::

  magic 4s | version u16 | type u16 | seq u32 | flags u32 | t_send f64 | payload 32 B | crc32 u32

The CRC (``zlib.crc32``) covers every byte before it. Payload layouts per type and the rules
below are documented in ``docs/PROTOCOL.md``; this module is the reference implementation.

``decode`` never raises on a bytes-like input: it returns a ``Message`` or a parse ``Reason``.
A ``Receiver`` (one per peer) then drops duplicated, out-of-order and stale messages and counts
every datagram by outcome, so ``received == accepted + sum(drops)`` holds at all times.
Needs only the standard library.
"""

from __future__ import annotations

import enum
import math
import struct
import time
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import ClassVar

MAGIC = b"RGSP"
VERSION = 1
HEADER = struct.Struct("<4sHHIId")
PAYLOAD_SIZE = 32
CRC = struct.Struct("<I")
SIZE = HEADER.size + PAYLOAD_SIZE + CRC.size
PAYLOAD_OFFSET = HEADER.size
CRC_OFFSET = HEADER.size + PAYLOAD_SIZE
# Magic and version are read before the length check, so a peer speaking another version (whose
# messages may have another size) is reported as bad_version rather than short/long.
_PREFIX = struct.Struct("<4sH")

SEQ_MOD = 1 << 32
_SEQ_HALF = 1 << 31

WRIST_LIMIT_RAD = 0.88
"""Commanded wrist targets (COMMAND, GLOVE) must lie in [-0.88, 0.88] rad, the hand's range."""
WRIST_MEASURED_LIMIT_RAD = math.pi
"""Measured angles may overshoot the command range a little; beyond pi a reading is a fault."""
WRIST_VELOCITY_LIMIT_RAD_S = 50.0
"""Sanity bound on the measured wrist velocity; a real wrist is an order of magnitude slower."""
RAIL_LIMIT_MM = 1000.0
"""Sanity bound on RESET positions along the palm rail (the rail itself is far shorter)."""


class MsgType(enum.IntEnum):
  """The ``type`` field."""

  COMMAND = 1
  FEEDBACK = 2
  GLOVE = 3
  RESET = 4
  ACK = 5


class Reason(enum.StrEnum):
  """Why a datagram was not accepted. The first group comes from ``decode``, the rest from
  ``Receiver``; the value is the key in ``Receiver.counts``."""

  SHORT = "short"
  LONG = "long"
  BAD_MAGIC = "bad_magic"
  BAD_VERSION = "bad_version"
  BAD_CRC = "bad_crc"
  BAD_TYPE = "bad_type"
  BAD_FLAGS = "bad_flags"
  NON_FINITE = "non_finite"
  OUT_OF_RANGE = "out_of_range"
  UNEXPECTED_TYPE = "unexpected_type"
  DUPLICATE = "duplicate"
  OUT_OF_ORDER = "out_of_order"
  STALE = "stale"
  FUTURE = "future"


FILTER_REASONS = (
  Reason.UNEXPECTED_TYPE,
  Reason.DUPLICATE,
  Reason.OUT_OF_ORDER,
  Reason.STALE,
  Reason.FUTURE,
)
"""Reasons ``Receiver`` adds; every other Reason comes from ``decode``."""
PARSE_REASONS = tuple(r for r in Reason if r not in FILTER_REASONS)


class CommandFlag(enum.IntFlag):
  """``flags`` of a COMMAND."""

  STOP = 1 << 0
  """Latched stop: the robot brakes the wrist and ignores ``wrist_target_rad`` while set."""


class Fault(enum.IntFlag):
  """``flags`` of a FEEDBACK: faults the robot reports; zero means healthy."""

  ESTOP = 1 << 0
  JOINT_LIMIT = 1 << 1
  OVERCURRENT = 1 << 2
  COMM_TIMEOUT = 1 << 3
  """The robot's own watchdog saw no valid COMMAND in time and is holding or stopped."""
  SENSOR = 1 << 4


class AckStatus(enum.IntEnum):
  """Result carried by an ACK."""

  OK = 0
  REFUSED = 1
  """The request was valid on the wire but not executable (for example an unreachable goal)."""
  BUSY = 2


_MSG_TYPES = frozenset(int(t) for t in MsgType)
_ACK_STATUSES = frozenset(int(s) for s in AckStatus)


def _finite(*xs: float) -> bool:
  return all(math.isfinite(x) for x in xs)


def _in(x: float, lo: float, hi: float) -> bool:
  return lo <= x <= hi


Problem = tuple[Reason, str] | None
"""A validation result: None, or the reason and a message naming the field and its value."""


def _target_and_grip_problem(wrist_target_rad: float, grip: float) -> Problem:
  """The checks of a wrist target and a grip command, shared by ``Command`` and ``Glove``."""
  if not _finite(wrist_target_rad, grip):
    return Reason.NON_FINITE, f"wrist_target_rad={wrist_target_rad}, grip={grip}"
  if not _in(wrist_target_rad, -WRIST_LIMIT_RAD, WRIST_LIMIT_RAD):
    return Reason.OUT_OF_RANGE, f"wrist_target_rad={wrist_target_rad} not in ±{WRIST_LIMIT_RAD}"
  if not _in(grip, 0.0, 1.0):
    return Reason.OUT_OF_RANGE, f"grip={grip} not in [0, 1]"
  return None


@dataclass(frozen=True)
class Command:
  """Controller -> robot, every control tick: where the wrist should go and the grip."""

  TYPE: ClassVar[MsgType] = MsgType.COMMAND
  FORMAT: ClassVar[struct.Struct] = struct.Struct("<dd16x")
  FLAGS: ClassVar[int] = int(CommandFlag.STOP)

  wrist_target_rad: float
  """Wrist position target, rad, in [-WRIST_LIMIT_RAD, WRIST_LIMIT_RAD]."""
  grip: float = 0.0
  """0 open, 1 closed (the policy sends exactly 0 or 1; values between are a partial grip)."""
  stop: bool = False
  """Latched stop request (flag bit ``CommandFlag.STOP``)."""

  def problem(self) -> Problem:
    return _target_and_grip_problem(self.wrist_target_rad, self.grip)

  def _pack(self) -> tuple[int, tuple]:
    return (CommandFlag.STOP if self.stop else 0), (self.wrist_target_rad, self.grip)

  @classmethod
  def _unpack(cls, flags: int, fields: tuple) -> Command:
    return cls(float(fields[0]), float(fields[1]), bool(flags & CommandFlag.STOP))


@dataclass(frozen=True)
class Feedback:
  """Robot -> controller, every robot tick: measured wrist state, grip state, faults."""

  TYPE: ClassVar[MsgType] = MsgType.FEEDBACK
  FORMAT: ClassVar[struct.Struct] = struct.Struct("<ddd8x")
  FLAGS: ClassVar[int] = int(sum(Fault))

  wrist_angle_rad: float
  """Measured wrist angle, rad, |.| <= pi."""
  wrist_velocity_rad_s: float = 0.0
  """Measured wrist velocity, rad/s, |.| <= WRIST_VELOCITY_LIMIT_RAD_S."""
  grip_state: float = 0.0
  """Measured grip closure, 0 open .. 1 closed."""
  faults: Fault = Fault(0)
  """Fault bits (the ``flags`` field)."""

  def problem(self) -> Problem:
    v = (self.wrist_angle_rad, self.wrist_velocity_rad_s, self.grip_state)
    if not _finite(*v):
      return Reason.NON_FINITE, f"wrist_angle_rad, wrist_velocity_rad_s, grip_state = {v}"
    if not _in(self.wrist_angle_rad, -WRIST_MEASURED_LIMIT_RAD, WRIST_MEASURED_LIMIT_RAD):
      return Reason.OUT_OF_RANGE, f"wrist_angle_rad={self.wrist_angle_rad} not in ±pi"
    lim = WRIST_VELOCITY_LIMIT_RAD_S
    if not _in(self.wrist_velocity_rad_s, -lim, lim):
      return Reason.OUT_OF_RANGE, f"wrist_velocity_rad_s={self.wrist_velocity_rad_s} not in ±{lim}"
    if not _in(self.grip_state, 0.0, 1.0):
      return Reason.OUT_OF_RANGE, f"grip_state={self.grip_state} not in [0, 1]"
    return None

  def _pack(self) -> tuple[int, tuple]:
    return int(self.faults), (self.wrist_angle_rad, self.wrist_velocity_rad_s, self.grip_state)

  @classmethod
  def _unpack(cls, flags: int, fields: tuple) -> Feedback:
    return cls(float(fields[0]), float(fields[1]), float(fields[2]), Fault(flags))


@dataclass(frozen=True)
class Glove:
  """Teleoperation streamer -> simulated robot: the operator's wrist target and grip."""

  TYPE: ClassVar[MsgType] = MsgType.GLOVE
  FORMAT: ClassVar[struct.Struct] = struct.Struct("<dd16x")
  FLAGS: ClassVar[int] = 0

  wrist_target_rad: float
  """Wrist position target, rad, in [-WRIST_LIMIT_RAD, WRIST_LIMIT_RAD]."""
  grip: float = 0.0
  """0 open, 1 closed."""

  def problem(self) -> Problem:
    return _target_and_grip_problem(self.wrist_target_rad, self.grip)

  def _pack(self) -> tuple[int, tuple]:
    return 0, (self.wrist_target_rad, self.grip)

  @classmethod
  def _unpack(cls, flags: int, fields: tuple) -> Glove:
    return cls(float(fields[0]), float(fields[1]))


@dataclass(frozen=True)
class Reset:
  """Controller -> robot: start a trial. The robot answers with an ACK naming this seq."""

  TYPE: ClassVar[MsgType] = MsgType.RESET
  FORMAT: ClassVar[struct.Struct] = struct.Struct("<ddQ8x")
  FLAGS: ClassVar[int] = 0

  goal_mm: float
  """Goal position along the rail, mm (G_p), |.| <= RAIL_LIMIT_MM."""
  object_mm: float = math.nan
  """Where to place the object, mm (O_p); NaN means leave it where it is."""
  seed: int = 0
  """Trial seed (u64) for whatever the robot or simulator randomises."""

  def problem(self) -> Problem:
    if not math.isfinite(self.goal_mm) or math.isinf(self.object_mm):
      return Reason.NON_FINITE, f"goal_mm={self.goal_mm}, object_mm={self.object_mm}"
    if not _in(self.goal_mm, -RAIL_LIMIT_MM, RAIL_LIMIT_MM):
      return Reason.OUT_OF_RANGE, f"goal_mm={self.goal_mm} not in ±{RAIL_LIMIT_MM}"
    if not math.isnan(self.object_mm) and not _in(self.object_mm, -RAIL_LIMIT_MM, RAIL_LIMIT_MM):
      return Reason.OUT_OF_RANGE, f"object_mm={self.object_mm} not in ±{RAIL_LIMIT_MM} or NaN"
    if not (isinstance(self.seed, int) and 0 <= self.seed < 1 << 64):
      return Reason.OUT_OF_RANGE, f"seed={self.seed!r} is not a u64"
    return None

  def _pack(self) -> tuple[int, tuple]:
    return 0, (self.goal_mm, self.object_mm, self.seed)

  @classmethod
  def _unpack(cls, flags: int, fields: tuple) -> Reset:
    return cls(float(fields[0]), float(fields[1]), int(fields[2]))

  def same_as(self, other: Reset) -> bool:
    """Equality that treats two NaN ``object_mm`` as equal (dataclass ``==`` does not)."""
    both_nan = math.isnan(self.object_mm) and math.isnan(other.object_mm)
    return (
      self.goal_mm == other.goal_mm
      and (both_nan or self.object_mm == other.object_mm)
      and self.seed == other.seed
    )


@dataclass(frozen=True)
class Ack:
  """Robot -> controller: answer to a one-shot request (RESET), naming its type and seq."""

  TYPE: ClassVar[MsgType] = MsgType.ACK
  FORMAT: ClassVar[struct.Struct] = struct.Struct("<HHI24x")
  FLAGS: ClassVar[int] = 0

  acked_type: MsgType
  acked_seq: int
  status: AckStatus = AckStatus.OK

  def problem(self) -> Problem:
    if self.acked_type not in _MSG_TYPES:
      return Reason.OUT_OF_RANGE, f"acked_type={self.acked_type!r} is not a message type"
    if self.status not in _ACK_STATUSES:
      return Reason.OUT_OF_RANGE, f"status={self.status!r} is not an AckStatus"
    if not (isinstance(self.acked_seq, int) and 0 <= self.acked_seq < SEQ_MOD):
      return Reason.OUT_OF_RANGE, f"acked_seq={self.acked_seq!r} is not a u32"
    return None

  def _pack(self) -> tuple[int, tuple]:
    return 0, (int(self.acked_type), int(self.status), self.acked_seq)

  @classmethod
  def _unpack(cls, flags: int, fields: tuple) -> Ack | Problem:
    t, status, seq = fields
    if t not in _MSG_TYPES or status not in _ACK_STATUSES:
      return Reason.OUT_OF_RANGE, f"acked_type={t}, status={status}"
    return cls(MsgType(t), int(seq), AckStatus(status))


Body = Command | Feedback | Glove | Reset | Ack
BODY_TYPES: dict[MsgType, type] = {c.TYPE: c for c in (Command, Feedback, Glove, Reset, Ack)}
for _c in BODY_TYPES.values():
  assert _c.FORMAT.size == PAYLOAD_SIZE, (_c.__name__, _c.FORMAT.size)


@dataclass(frozen=True)
class Message:
  """A decoded datagram: the sender's sequence number and clock, and the typed payload."""

  seq: int
  """Per-sender sequence number, u32, +1 per message sent (any type), wrapping at 2**32."""
  t_send: float
  """Sender's ``time.monotonic()`` when it encoded the message, seconds."""
  body: Body

  @property
  def type(self) -> MsgType:
    return self.body.TYPE

  def encode(self) -> bytes:
    return encode(self.body, self.seq, self.t_send)


def encode(body: Body, seq: int, t_send: float) -> bytes:
  """Packs one message. Raises ValueError naming the field for anything ``decode`` would reject,
  so a sender can never put an invalid message on the wire."""
  if not (isinstance(seq, int) and 0 <= seq < SEQ_MOD):
    raise ValueError(f"seq={seq!r} is not a u32")
  if not math.isfinite(t_send):
    raise ValueError(f"t_send={t_send} is not finite")
  problem = body.problem()
  if problem is not None:
    raise ValueError(f"{type(body).__name__}: {problem[0].value}: {problem[1]}")
  flags, fields = body._pack()
  if int(flags) & ~body.FLAGS:
    raise ValueError(f"{type(body).__name__}: flags {int(flags):#x} outside {body.FLAGS:#x}")
  head = HEADER.pack(MAGIC, VERSION, int(body.TYPE), seq, int(flags), float(t_send))
  data = head + body.FORMAT.pack(*fields)
  return data + CRC.pack(zlib.crc32(data))


def decode(data: bytes | bytearray | memoryview) -> Message | Reason:
  """Parses one datagram; returns a Message or the parse Reason. Never raises on bytes-likes.

  Checks run in this order (the first failure is the reason): fewer than 6 bytes -> short;
  magic -> bad_magic; version -> bad_version; length -> short/long; CRC -> bad_crc; type ->
  bad_type; flag bits unknown to the type -> bad_flags; NaN/Inf -> non_finite; bounds ->
  out_of_range. A bit flip therefore reads as bad_magic in bytes 0-3, bad_version in 4-5 and
  bad_crc anywhere else.
  """
  data = bytes(data)
  n = len(data)
  if n < _PREFIX.size:
    return Reason.SHORT
  magic, version = _PREFIX.unpack_from(data)
  if magic != MAGIC:
    return Reason.BAD_MAGIC
  if version != VERSION:
    return Reason.BAD_VERSION
  if n != SIZE:
    return Reason.SHORT if n < SIZE else Reason.LONG
  if CRC.unpack_from(data, CRC_OFFSET)[0] != zlib.crc32(memoryview(data)[:CRC_OFFSET]):
    return Reason.BAD_CRC
  _, _, mtype, seq, flags, t_send = HEADER.unpack_from(data)
  cls = BODY_TYPES.get(mtype)  # IntEnum keys hash as ints
  if cls is None:
    return Reason.BAD_TYPE
  if flags & ~cls.FLAGS:
    return Reason.BAD_FLAGS
  if not math.isfinite(t_send):
    return Reason.NON_FINITE
  body = cls._unpack(flags, cls.FORMAT.unpack_from(data, PAYLOAD_OFFSET))
  if isinstance(body, tuple):
    return body[0]
  problem = body.problem()
  if problem is not None:
    return problem[0]
  return Message(seq, t_send, body)


class Sender:
  """Stamps outgoing messages with this sender's sequence number and monotonic time."""

  def __init__(self, start_seq: int = 0, clock: Callable[[], float] = time.monotonic):
    if not 0 <= start_seq < SEQ_MOD:
      raise ValueError(f"start_seq={start_seq} is not a u32")
    self.next_seq = start_seq
    self._clock = clock

  def pack(self, body: Body, t_send: float | None = None) -> bytes:
    """Encodes ``body`` with the next seq (then advances it, wrapping) and ``t_send`` or now."""
    data = encode(body, self.next_seq, self._clock() if t_send is None else t_send)
    self.next_seq = (self.next_seq + 1) % SEQ_MOD
    return data


def seq_newer(a: int, b: int) -> bool:
  """True when u32 ``a`` is after ``b`` in serial-number arithmetic (RFC 1982): 0 < a-b < 2**31."""
  return 0 < (a - b) % SEQ_MOD < _SEQ_HALF


class Receiver:
  """Filters the datagrams of one peer and counts every outcome.

  A decoded message is dropped as ``unexpected_type`` (not in ``types``), ``duplicate`` (its seq
  was already accepted, within the last ``window`` seqs), ``out_of_order`` (its seq is older than
  the newest accepted one: late messages are useless to a controller), ``stale`` (older than
  ``max_age_s``) or, with a known ``clock_offset_s``, ``future`` (stamped more than ``max_age_s``
  after it was received). Sequence comparison is modulo 2**32 (``seq_newer``), so wraparound is seamless.

  Age. The sender stamps ``t_send`` from its own monotonic clock; the receiver estimates the
  clock offset ``theta`` with a min-filter over ``t_recv - t_send`` (offset plus the smallest
  latency seen), so ``age = t_recv - t_send - theta`` is the latency in excess of the best one
  seen. theta starts at the first accepted message and rises by at most ``drift`` s/s between
  messages so a slowly drifting clock on another host cannot make every message look stale. The
  first messages are judged leniently if they themselves arrived late. Pass ``clock_offset_s``
  (0.0 when both ends share one host's monotonic clock) to use a known offset instead; then
  ``age`` is the true latency.

  Order uses both clocks of the sender: a message is in order when its seq is newer *and* its
  ``t_send`` is not older than the newest accepted message's. A message whose seq is not newer
  but whose ``t_send`` is strictly newer can only come from a restarted sender (a reordered or
  duplicated datagram carries its original, older timestamp); the receiver resynchronises on it
  and counts ``restart``. A newer seq with an older ``t_send`` is a straggler from before the
  restart and is out of order. A peer on another host that reboots (its monotonic clock restarts near 0) is not
  detected: call ``reset()``.

  ``counts`` has ``received``, ``accepted``, ``restart`` and one key per ``Reason``;
  ``received == accepted + dropped`` always (``restart`` is an event, not a drop).
  """

  def __init__(
    self,
    max_age_s: float = 0.1,
    *,
    types: Iterable[MsgType] | None = None,
    clock_offset_s: float | None = None,
    drift: float = 1e-4,
    window: int = 64,
    clock: Callable[[], float] = time.monotonic,
  ):
    if not max_age_s > 0:
      raise ValueError(f"max_age_s={max_age_s} must be > 0")
    if not 1 <= window <= 1024:
      raise ValueError(f"window={window} must be in [1, 1024]")
    if clock_offset_s is not None and not math.isfinite(clock_offset_s):
      raise ValueError(f"clock_offset_s={clock_offset_s} must be finite or None")
    self.max_age_s = max_age_s
    self.types = None if types is None else frozenset(MsgType(t) for t in types)
    self.clock_offset_s = clock_offset_s
    self.drift = drift
    self.window = window
    self.clock = clock
    self.counts: dict[str, int] = {"received": 0, "accepted": 0, "restart": 0}
    self.counts |= {r.value: 0 for r in Reason}
    self.reset()

  def reset(self) -> None:
    """Forgets the peer's sequence and clock state (counts are kept)."""
    self._top: int | None = None  # newest accepted seq
    self._top_t = -math.inf  # its t_send
    self._seen = 0  # bit i set: seq (top - i) was accepted
    self._theta: float | None = self.clock_offset_s
    self._theta_t = 0.0  # t_recv when theta was last updated

  @property
  def dropped(self) -> int:
    return sum(self.counts[r.value] for r in Reason)

  @property
  def newest_seq(self) -> int | None:
    return self._top

  @property
  def offset_s(self) -> float | None:
    """Current estimate of (receiver clock - sender clock), latency included; None before data."""
    return self._theta

  def accept(
    self, data: bytes | bytearray | memoryview, t_recv: float | None = None
  ) -> Message | Reason:
    """Decodes and filters one datagram received at ``t_recv`` (receiver clock, default now)."""
    self.counts["received"] += 1
    msg = decode(data)
    if isinstance(msg, Reason):
      self.counts[msg.value] += 1
      return msg
    verdict = self._filter(msg, self.clock() if t_recv is None else t_recv)
    self.counts[verdict.value if isinstance(verdict, Reason) else "accepted"] += 1
    return verdict

  def _filter(self, msg: Message, t_recv: float) -> Message | Reason:
    if self.types is not None and msg.type not in self.types:
      return Reason.UNEXPECTED_TYPE
    top, seen, theta = self._top, self._seen, self._theta
    restart = False
    if top is not None and seq_newer(msg.seq, top) and msg.t_send < self._top_t:
      return Reason.OUT_OF_ORDER  # a straggler from before a restart: newer seq, older clock
    if top is not None and not seq_newer(msg.seq, top):
      if msg.t_send <= self._top_t:
        back = (top - msg.seq) % SEQ_MOD
        dup = back < self.window and (seen >> back) & 1
        return Reason.DUPLICATE if dup else Reason.OUT_OF_ORDER
      restart, top, theta = True, None, self.clock_offset_s
    # Nothing is committed until the message passes the age checks, so a stale datagram (even one
    # that looks like a restart) leaves the receiver's state exactly as it was.
    sample = t_recv - msg.t_send
    # From the future (a known offset only): stamped later than it was received by more than
    # max_age_s. A sender clock that stepped forward or a corrupt stamp; accepted, it would stay
    # the newest and every later message would be out of order. An estimated offset cannot tell
    # it from a first message that came late (theta only falls to it), so it is not judged there.
    if self.clock_offset_s is not None and sample - self.clock_offset_s < -self.max_age_s:
      return Reason.FUTURE
    if self.clock_offset_s is None:
      theta = (
        sample if theta is None else min(theta + self.drift * (t_recv - self._theta_t), sample)
      )
    if sample - theta > self.max_age_s:
      return Reason.STALE
    if top is None:
      seen = 1
    else:
      shift = (msg.seq - top) % SEQ_MOD
      seen = ((seen << shift) | 1) & ((1 << self.window) - 1) if shift < self.window else 1
    self._top, self._top_t, self._seen = msg.seq, msg.t_send, seen
    self._theta, self._theta_t = theta, t_recv
    self.counts["restart"] += restart
    return msg
