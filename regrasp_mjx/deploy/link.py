"""UDP endpoints for the protocol, and a seeded lossy channel for fault-injection tests.

``UdpEndpoint`` owns one non-blocking datagram socket: ``send`` stamps and sends a message,
``recv`` waits up to a timeout and returns every accepted message, ``drain`` empties the socket
without waiting and returns the newest one (what a control loop wants). Every datagram goes
through the endpoint's ``protocol.Receiver``, so drops are counted by reason.

``LossyChannel`` impairs a stream of datagrams in-process (loss, duplication, reordering,
bit flips, truncation, delay) from a seeded ``numpy.random.Generator``, so a fault test is the
same on every run. ``LossySocket`` puts one on an endpoint's send path over a real socket.
Binds default to 127.0.0.1; nothing here opens a socket on another interface unless asked to
(``local_address_for`` names the one interface that reaches a given peer).
"""

from __future__ import annotations

import heapq
import select
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from regrasp_mjx.deploy import protocol

Address = tuple[str, int]
LOOPBACK = "127.0.0.1"
_RECV_BUFFER = 2048  # larger than any datagram we send, so oversized ones are seen as "long"
_SOCKET_BUFFER = 1 << 20  # room for ~1000 queued datagrams between two drains


def local_address_for(peer: Address) -> str:
  """The local IPv4 address this host's routes use to reach ``peer`` (its host resolved), as a
  connected UDP socket reports it (connect sends nothing): 127.0.0.1 for a loopback peer, else
  the one interface facing it. A socket bound to 127.0.0.1 cannot send to another host
  (EINVAL), and 0.0.0.0 would listen on every interface; this binds the one that is needed.
  OSError when no route leads to ``peer``."""
  with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
    probe.connect(peer)
    return probe.getsockname()[0]


class DatagramSocket(Protocol):
  """What ``UdpEndpoint`` needs of a socket; ``socket.socket`` and ``LossySocket`` provide it."""

  def sendto(self, data: bytes, address: Address, /) -> int: ...
  def recvfrom_into(self, buffer: bytearray, nbytes: int = 0, /) -> tuple[int, Any]: ...
  def fileno(self) -> int: ...
  def close(self) -> None: ...


class UdpEndpoint:
  """One end of the link: a UDP socket bound to ``bind``, talking to ``peer``.

  With ``peer`` given (resolved once), datagrams from any other address are dropped and counted
  as ``foreign``. With ``peer=None`` (a server), datagrams from anywhere are accepted and
  ``peer`` becomes the source of the newest accepted message, so ``send`` answers it.
  ``wrap`` receives the bound socket and returns what is used instead (e.g. a LossySocket).
  """

  def __init__(
    self,
    bind: Address = (LOOPBACK, 0),
    peer: Address | None = None,
    *,
    receiver: protocol.Receiver | None = None,
    sender: protocol.Sender | None = None,
    wrap: Callable[[socket.socket], DatagramSocket] | None = None,
    clock: Callable[[], float] = time.monotonic,
  ):
    self.peer = None if peer is None else resolve(peer)  # before the socket: nothing to leak
    self._raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
      self._raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _SOCKET_BUFFER)
      self._raw.bind(bind)
      self._raw.setblocking(False)
    except OSError:
      self._raw.close()
      raise
    self._sock: DatagramSocket = self._raw if wrap is None else wrap(self._raw)
    self._fixed_peer = peer is not None
    self.clock = clock
    self.receiver = receiver if receiver is not None else protocol.Receiver(clock=clock)
    self.sender = sender if sender is not None else protocol.Sender(clock=clock)
    self._buf = bytearray(_RECV_BUFFER)
    self._counts = {"sent": 0, "send_errors": 0, "foreign": 0, "socket_errors": 0}
    self.last_send_error: OSError | None = None

  @property
  def address(self) -> Address:
    """The bound (host, port); the port is the ephemeral one when bound to port 0."""
    return self._raw.getsockname()

  @property
  def socket(self) -> DatagramSocket:
    """The socket in use (the wrapper when ``wrap`` was given)."""
    return self._sock

  @property
  def counts(self) -> dict[str, int]:
    """The receiver's counts plus sent, send_errors, foreign and socket_errors."""
    return self.receiver.counts | self._counts

  def send(self, body: protocol.Body, peer: Address | None = None) -> bool:
    """Stamps and sends one message to ``peer`` (default ``self.peer``).

    Returns False, counting ``send_errors`` and keeping the error in ``last_send_error``, when
    the OS refuses the datagram: a control loop must keep running and let its watchdog act.
    Raises ValueError for an invalid body (a programming error) and when no peer is known.
    """
    return self.send_bytes(self.sender.pack(body), peer)

  def send_bytes(self, data: bytes, peer: Address | None = None) -> bool:
    """Sends raw bytes (already encoded, or deliberately malformed in tests)."""
    dest = peer if peer is not None else self.peer
    if dest is None:
      raise ValueError("no peer: pass peer= to send or to the constructor")
    try:
      self._sock.sendto(data, dest)
    except OSError as e:  # ENOBUFS, EAGAIN when the send buffer is full, unreachable network
      self._counts["send_errors"] += 1
      self.last_send_error = e
      return False
    self._counts["sent"] += 1
    return True

  def recv(self, timeout_s: float, max_datagrams: int = 1024) -> list[protocol.Message]:
    """Waits up to ``timeout_s`` for a datagram, then drains what is pending without waiting.

    Returns the accepted messages in arrival order (possibly empty). At most ``max_datagrams``
    are read per call so a flood cannot starve the caller's loop.
    """
    deadline = time.monotonic() + max(0.0, timeout_s)
    while True:
      remaining = deadline - time.monotonic()
      try:
        ready, _, _ = select.select([self._sock], [], [], max(0.0, remaining))
      except InterruptedError:  # pragma: no cover - Python retries EINTR itself since 3.5
        ready = []
      if ready:
        return self._read(max_datagrams)
      if remaining <= 0:
        return []

  def drain(self, max_datagrams: int = 1024) -> protocol.Message | None:
    """Reads every pending datagram without waiting; returns the newest accepted message.

    The receiver only accepts increasing sequence numbers, so the last accepted one is the
    newest the peer sent.
    """
    got = self._read(max_datagrams)
    return got[-1] if got else None

  def _read(self, max_datagrams: int) -> list[protocol.Message]:
    out = []
    for _ in range(max_datagrams):
      try:
        n, src = self._sock.recvfrom_into(self._buf)
      except (BlockingIOError, InterruptedError):
        break
      except OSError:  # e.g. ECONNREFUSED from an earlier ICMP error: count it and carry on
        self._counts["socket_errors"] += 1
        continue
      if self._fixed_peer and src != self.peer:
        self._counts["foreign"] += 1
        continue
      msg = self.receiver.accept(memoryview(self._buf)[:n], self.clock())
      if isinstance(msg, protocol.Message):
        out.append(msg)
        if not self._fixed_peer:
          self.peer = src
    return out

  def close(self) -> None:
    self._sock.close()
    if self._sock is not self._raw:
      self._raw.close()

  def __enter__(self) -> UdpEndpoint:
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def resolve(addr: Address) -> Address:
  """Resolves a host name to IPv4 once, so source addresses compare equal to ``peer``."""
  host, port = addr
  info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
  return info[0][4][0], int(info[0][4][1])


@dataclass(frozen=True, kw_only=True)
class Impairments:
  """What a LossyChannel does to each datagram, in this order: lose it; duplicate it; then, per
  copy, corrupt, truncate, hold back for reordering, delay."""

  loss: float = 0.0
  """Probability a datagram is lost."""
  duplicate: float = 0.0
  """Probability a datagram is delivered twice (each copy is then impaired independently)."""
  reorder: float = 0.0
  """Probability a copy is held back and released after the next ``reorder_after`` copies."""
  reorder_after: int = 3
  corrupt: float = 0.0
  """Probability of flipping 1 to ``max_bit_flips`` random bits of a copy."""
  max_bit_flips: int = 3
  truncate: float = 0.0
  """Probability of cutting 1 to all bytes off the end of a copy."""
  delay_s: float = 0.0
  """Fixed latency added to every copy."""
  jitter_s: float = 0.0
  """Extra latency, uniform in [0, jitter_s]; copies are delivered in arrival-time order, so
  jitter larger than the send interval also reorders."""

  def __post_init__(self):
    for name in ("loss", "duplicate", "reorder", "corrupt", "truncate"):
      p = getattr(self, name)
      if not 0.0 <= p <= 1.0:
        raise ValueError(f"{name}={p} is not a probability")
    if self.reorder_after < 1 or self.max_bit_flips < 1:
      raise ValueError(f"reorder_after={self.reorder_after}, max_bit_flips={self.max_bit_flips}")
    if not (self.delay_s >= 0 and self.jitter_s >= 0):
      raise ValueError(f"delay_s={self.delay_s}, jitter_s={self.jitter_s} must be >= 0")


class LossyChannel:
  """An in-process, seeded, impaired datagram pipe. ``send`` puts a datagram in, ``receive``
  takes out those due by ``now``, ``flush`` everything still inside (held ones included).

  For a seed and a sequence of (``send``, ``receive``) calls with the same ``now`` values the
  output is identical. ``counts``: sent, lost, duplicated, corrupted, truncated, reordered,
  delivered; after a ``flush``, ``delivered == sent - lost + duplicated``.
  """

  def __init__(
    self, impairments: Impairments, seed: int, clock: Callable[[], float] = time.monotonic
  ):
    self.impairments = impairments
    self._rng = np.random.default_rng(seed)
    self._clock = clock
    self._held: list[list] = []  # [copies still to pass, data, meta]
    self._queue: list[tuple[float, int, bytes, Any]] = []  # heap by (due time, arrival order)
    self._order = 0
    self.counts = dict.fromkeys(
      ("sent", "lost", "duplicated", "corrupted", "truncated", "reordered", "delivered"), 0
    )

  @property
  def pending(self) -> int:
    return len(self._queue) + len(self._held)

  def send(self, data: bytes, now: float | None = None, meta: Any = None) -> None:
    """Feeds one datagram in at ``now``; ``meta`` travels with it (LossySocket: the address)."""
    imp, rng = self.impairments, self._rng
    now = self._clock() if now is None else now
    self.counts["sent"] += 1
    if rng.random() < imp.loss:
      self.counts["lost"] += 1
      return
    copies = 1
    if rng.random() < imp.duplicate:
      copies = 2
      self.counts["duplicated"] += 1
    for _ in range(copies):
      self._pass_one(self._impair(bytes(data)), now, meta)

  def _impair(self, data: bytes) -> bytes:
    imp, rng = self.impairments, self._rng
    if data and rng.random() < imp.corrupt:
      buf = bytearray(data)
      n_bits = int(rng.integers(1, imp.max_bit_flips + 1))
      for bit in rng.choice(len(buf) * 8, size=min(n_bits, len(buf) * 8), replace=False):
        buf[bit // 8] ^= 1 << (bit % 8)
      data = bytes(buf)
      self.counts["corrupted"] += 1
    if data and rng.random() < imp.truncate:
      data = data[: int(rng.integers(0, len(data)))]
      self.counts["truncated"] += 1
    return data

  def _pass_one(self, data: bytes, now: float, meta: Any) -> None:
    imp = self.impairments
    released = []
    for h in self._held:
      h[0] -= 1
    while self._held and self._held[0][0] <= 0:
      released.append(self._held.pop(0))
    if self._rng.random() < imp.reorder:
      self._held.append([imp.reorder_after, data, meta])
      self.counts["reordered"] += 1
    else:
      self._enqueue(data, now, meta)
    for _, d, m in released:  # after the copy that released them, so they arrive late
      self._enqueue(d, now, m)

  def _enqueue(self, data: bytes, now: float, meta: Any) -> None:
    imp = self.impairments
    due = now + imp.delay_s + (self._rng.uniform(0.0, imp.jitter_s) if imp.jitter_s else 0.0)
    heapq.heappush(self._queue, (due, self._order, data, meta))
    self._order += 1

  def receive_with_meta(self, now: float | None = None) -> list[tuple[bytes, Any]]:
    now = self._clock() if now is None else now
    out = []
    while self._queue and self._queue[0][0] <= now:
      _, _, data, meta = heapq.heappop(self._queue)
      out.append((data, meta))
    self.counts["delivered"] += len(out)
    return out

  def receive(self, now: float | None = None) -> list[bytes]:
    """Datagrams due by ``now``, in delivery order."""
    return [d for d, _ in self.receive_with_meta(now)]

  def flush_with_meta(self) -> list[tuple[bytes, Any]]:
    for _, data, meta in self._held:
      self._enqueue(data, -float("inf"), meta)
    self._held.clear()
    out = [heapq.heappop(self._queue)[2:] for _ in range(len(self._queue))]
    self.counts["delivered"] += len(out)
    return out

  def flush(self) -> list[bytes]:
    """Everything still in the channel, held-back copies last-in-order, ignoring delays."""
    return [d for d, _ in self.flush_with_meta()]


class LossySocket:
  """A socket whose ``sendto`` goes through a LossyChannel; every other call is the socket's.

  Datagrams held back or delayed leave on a later ``sendto``, ``pump`` or ``flush``.
  """

  def __init__(
    self,
    sock: socket.socket,
    impairments: Impairments,
    seed: int,
    clock: Callable[[], float] = time.monotonic,
  ):
    self._sock = sock
    self.channel = LossyChannel(impairments, seed, clock)

  def sendto(self, data: bytes, address: Address, /) -> int:
    self.channel.send(data, meta=address)
    self.pump()
    return len(data)

  def pump(self, now: float | None = None) -> int:
    """Sends the datagrams that are due; returns how many."""
    return self._out(self.channel.receive_with_meta(now))

  def flush(self) -> int:
    """Sends everything still in the channel; returns how many."""
    return self._out(self.channel.flush_with_meta())

  def _out(self, items: list[tuple[bytes, Any]]) -> int:
    for data, addr in items:
      self._sock.sendto(data, addr)
    return len(items)

  def __getattr__(self, name: str) -> Any:
    return getattr(self._sock, name)
