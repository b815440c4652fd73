"""UDP endpoints on 127.0.0.1 and the seeded lossy channel of ``regrasp_mjx.deploy.link``.

Every socket binds 127.0.0.1 port 0 (ephemeral); every loop is bounded in count and in time.
The fault tests check that whatever the channel does, the receiver accepts only intact messages
in increasing order, and that every datagram is accounted for.
"""

import math
import socket
import time

import pytest

from regrasp_mjx.deploy import link
from regrasp_mjx.deploy import protocol as p

LOCAL = ("127.0.0.1", 0)


def _pair(**robot_kw):
  """A controller and a robot endpoint talking to each other on ephemeral loopback ports."""
  robot = link.UdpEndpoint(
    LOCAL, receiver=p.Receiver(1.0, clock_offset_s=0.0, types=[p.MsgType.COMMAND]), **robot_kw
  )
  ctrl = link.UdpEndpoint(
    LOCAL, peer=robot.address, receiver=p.Receiver(1.0, types=[p.MsgType.FEEDBACK])
  )
  robot.peer = ctrl.address
  return ctrl, robot


def test_udp_round_trips():
  ctrl, robot = _pair()
  with ctrl, robot:
    assert ctrl.address[0] == robot.address[0] == "127.0.0.1"
    assert ctrl.address[1] != 0 and robot.address[1] != 0
    deadline = time.monotonic() + 10.0
    n = 300
    for i in range(n):
      target = 0.88 * math.sin(i / 10)
      assert ctrl.send(p.Command(target, float(i % 2)))
      got = robot.recv(timeout_s=1.0)
      assert [m.body.wrist_target_rad for m in got] == [target]
      assert robot.send(p.Feedback(got[0].body.wrist_target_rad, 0.0, got[0].body.grip))
      back = ctrl.recv(timeout_s=1.0)
      assert len(back) == 1 and back[0].body.wrist_angle_rad == target and back[0].seq == i
      assert time.monotonic() < deadline
    assert robot.counts["accepted"] == ctrl.counts["accepted"] == n
    assert robot.counts["received"] == n and robot.receiver.dropped == 0
    assert ctrl.counts["sent"] == robot.counts["sent"] == n


def test_drain_returns_newest_of_a_burst():
  ctrl, robot = _pair()
  with ctrl, robot:
    for i in range(200):
      ctrl.send(p.Command(0.001 * i))
    deadline = time.monotonic() + 5.0
    newest, seen = None, 0
    while seen < 200 and time.monotonic() < deadline:
      robot.recv(timeout_s=0.2, max_datagrams=1)  # wait for the first, read one
      newest = robot.drain() or newest  # then everything else without waiting
      seen = robot.counts["received"]
    assert seen == 200 and newest.seq == 199
    assert newest.body.wrist_target_rad == pytest.approx(0.199)
    assert robot.drain() is None  # nothing pending, returns at once


def test_recv_times_out_empty():
  with link.UdpEndpoint() as ep:
    t0 = time.monotonic()
    assert ep.recv(timeout_s=0.05) == []
    assert 0.04 <= time.monotonic() - t0 < 1.0
    assert ep.recv(timeout_s=0.0) == []


def test_foreign_and_malformed_datagrams_are_counted():
  ctrl, robot = _pair()
  robot_fixed = link.UdpEndpoint(LOCAL, peer=ctrl.address)
  with ctrl, robot, robot_fixed, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
    stranger.bind(LOCAL)
    stranger.sendto(p.encode(p.Command(0.1), 0, time.monotonic()), robot_fixed.address)
    ctrl.send_bytes(b"\x00" * 60, robot_fixed.address)
    ctrl.send(p.Command(0.2), robot_fixed.address)
    deadline = time.monotonic() + 5.0
    got = []
    while robot_fixed.counts["received"] + robot_fixed.counts["foreign"] < 3:
      got += robot_fixed.recv(timeout_s=0.2)
      assert time.monotonic() < deadline
    assert [m.body.wrist_target_rad for m in got] == [0.2]
    c = robot_fixed.counts
    assert (c["foreign"], c["bad_magic"], c["accepted"]) == (1, 1, 1)


def test_server_answers_whoever_spoke_last():
  with link.UdpEndpoint() as server, link.UdpEndpoint(peer=None) as client:
    client.peer = server.address
    with pytest.raises(ValueError, match="no peer"):
      server.send(p.Feedback(0.0))
    client.send(p.Reset(12.0, seed=3))
    got = server.recv(timeout_s=1.0)
    assert server.peer == client.address
    assert server.send(p.Ack(p.MsgType.RESET, got[0].seq, p.AckStatus.OK))
    ack = client.recv(timeout_s=1.0)[0].body
    assert (ack.acked_type, ack.acked_seq, ack.status) == (p.MsgType.RESET, 0, p.AckStatus.OK)


def test_send_error_is_counted_not_raised():
  with link.UdpEndpoint(peer=("127.0.0.1", 9)) as ep:
    assert not ep.send_bytes(b"x" * 70000)  # larger than any UDP datagram: EMSGSIZE
    assert ep.counts["send_errors"] == 1 and isinstance(ep.last_send_error, OSError)


def _remote_peer():
  """A documentation address (TEST-NET, RFC 5737; nobody answers) this host has a route to."""
  for host in ("192.0.2.1", "198.51.100.1", "203.0.113.1", "10.1.2.3"):
    try:
      local = link.local_address_for((host, 9))
    except OSError:
      continue
    if not local.startswith("127."):
      return (host, 9), local
  pytest.skip("this host has no route off the loopback interface")


def test_a_peer_on_another_host_gets_the_interface_that_reaches_it():
  # deploy.run and teleop bind link.local_address_for(robot): a socket on 127.0.0.1 cannot
  # send off the host (the OS refuses every datagram, EINVAL, which send only counts), so a
  # controller bound there would never reach a robot on another machine.
  from regrasp_mjx.deploy import run

  peer, local = _remote_peer()
  assert link.local_address_for(("127.0.0.1", 9)) == "127.0.0.1"
  assert run.bind_address(peer, None, "--robot") == (local, 0)
  assert run.bind_address(peer, "127.0.0.1:0", "--robot") == ("127.0.0.1", 0)
  with link.UdpEndpoint(peer=peer) as on_loopback:
    assert not on_loopback.send(p.Command(0.0))
    assert on_loopback.counts["send_errors"] == 1
  with link.UdpEndpoint(run.bind_address(peer, None, "--robot"), peer=peer) as ep:
    assert ep.address[0] == local and ep.send(p.Command(0.0)) and ep.counts["send_errors"] == 0


# --- Lossy channel ------------------------------------------------------------------------------


def test_channel_reorders_after_k_and_is_seeded():
  ch = link.LossyChannel(link.Impairments(reorder=1.0, reorder_after=2), seed=0)
  ch.send(b"a", now=0.0)  # held until two more pass; those are held too (reorder=1)
  assert ch.receive(now=0.0) == [] and ch.pending == 1
  ch2 = link.LossyChannel(link.Impairments(reorder=0.5, reorder_after=2), seed=3)
  for i in range(6):
    ch2.send(bytes([i]), now=0.0)
  out = ch2.receive(now=0.0) + ch2.flush()
  assert sorted(out) == [bytes([i]) for i in range(6)] and out != sorted(out)
  ch3 = link.LossyChannel(link.Impairments(reorder=0.5, reorder_after=2), seed=3)
  for i in range(6):
    ch3.send(bytes([i]), now=0.0)
  assert ch3.receive(now=0.0) + ch3.flush() == out


def test_channel_delay_and_impairments():
  ch = link.LossyChannel(link.Impairments(delay_s=0.1), seed=0)
  ch.send(b"x", now=1.0)
  assert ch.receive(now=1.05) == [] and ch.receive(now=1.1) == [b"x"]
  lossy = link.LossyChannel(link.Impairments(loss=1.0), seed=0)
  lossy.send(b"x", now=0.0)
  assert lossy.flush() == [] and lossy.counts["lost"] == 1
  bad = link.LossyChannel(link.Impairments(corrupt=1.0, max_bit_flips=1), seed=0)
  bad.send(bytes(8), now=0.0)
  (out,) = bad.receive(now=0.0)
  assert len(out) == 8 and sum(bin(b).count("1") for b in out) == 1
  cut = link.LossyChannel(link.Impairments(truncate=1.0), seed=0)
  cut.send(bytes(60), now=0.0)
  assert len(cut.receive(now=0.0)[0]) < 60
  with pytest.raises(ValueError, match="loss=1.5 is not a probability"):
    link.Impairments(loss=1.5)


def _run_lossy(loss: float, seed: int, n: int = 2000) -> tuple[dict, dict, list[int]]:
  """Streams n commands through an impaired channel on a simulated 100 Hz clock."""
  imp = link.Impairments(
    loss=loss,
    duplicate=0.05,
    reorder=0.05,
    reorder_after=3,
    corrupt=0.05,
    truncate=0.03,
    delay_s=0.002,
    jitter_s=0.03,  # up to 3 send intervals: reorders, and makes some messages stale
  )
  ch = link.LossyChannel(imp, seed=seed)
  sender = p.Sender()
  rx = p.Receiver(max_age_s=0.02)
  sent: dict[int, bytes] = {}
  accepted: list[int] = []

  def deliver(datagrams, now):
    for d in datagrams:
      out = rx.accept(d, t_recv=now)
      if isinstance(out, p.Message):
        # only intact messages get through: the bytes are exactly those sent with this seq
        assert out.encode() == sent[out.seq]
        accepted.append(out.seq)

  for i in range(n):
    now = i * 0.01
    data = sender.pack(p.Command(0.8 * math.sin(i / 50), float(i % 2)), t_send=now)
    sent[(sender.next_seq - 1) % p.SEQ_MOD] = data
    ch.send(data, now=now)
    deliver(ch.receive(now=now), now)
  deliver(ch.flush(), n * 0.01 + 1.0)
  return ch.counts, rx.counts, accepted


@pytest.mark.parametrize("loss", [0.01, 0.10, 0.50])
def test_lossy_channel_accepts_only_intact_in_order(loss):
  ch, rx, accepted = _run_lossy(loss, seed=7)
  # no duplicate and nothing out of order was accepted
  assert accepted == sorted(set(accepted))
  # every datagram is accounted for: what came out of the channel was received ...
  assert rx["received"] == ch["delivered"] == ch["sent"] - ch["lost"] + ch["duplicated"]
  dropped = sum(rx[r.value] for r in p.Reason)
  assert rx["received"] == rx["accepted"] + dropped
  # ... so sent = accepted + dropped-by-reason + lost - (extra copies made by duplication)
  assert ch["sent"] == rx["accepted"] + dropped + ch["lost"] - ch["duplicated"]
  assert ch["lost"] == pytest.approx(loss * ch["sent"], rel=0.3, abs=10)
  # the faults really happened and were caught for the right reasons
  assert rx["duplicate"] > 0 and rx["out_of_order"] > 0 and rx["stale"] > 0
  assert rx["bad_crc"] + rx["bad_magic"] + rx["bad_version"] > 0 and rx["short"] > 0
  assert rx["bad_crc"] + rx["bad_magic"] + rx["bad_version"] + rx["short"] >= ch["truncated"]
  assert rx["accepted"] > 0.3 * (1 - loss) * ch["sent"]


def test_lossy_channel_is_deterministic_for_a_seed():
  assert _run_lossy(0.1, seed=11, n=300) == _run_lossy(0.1, seed=11, n=300)
  assert _run_lossy(0.1, seed=11, n=300) != _run_lossy(0.1, seed=12, n=300)


def test_lossy_socket_over_real_udp():
  imp = link.Impairments(loss=0.1, duplicate=0.05, reorder=0.05, corrupt=0.05, truncate=0.03)
  robot = link.UdpEndpoint(LOCAL, receiver=p.Receiver(1.0, clock_offset_s=0.0))
  ctrl = link.UdpEndpoint(
    LOCAL, peer=robot.address, wrap=lambda s: link.LossySocket(s, imp, seed=5)
  )
  with robot, ctrl:
    sent = {}
    accepted = []
    deadline = time.monotonic() + 10.0
    for i in range(500):
      seq = ctrl.sender.next_seq
      ctrl.send(p.Command(0.001 * (i % 800), 1.0))
      sent[seq] = 0.001 * (i % 800)
      if i % 25 == 24:  # drain often so the kernel's receive buffer never overflows
        accepted += robot.recv(timeout_s=0.01)
    ctrl.socket.flush()
    chan = ctrl.socket.channel.counts
    while robot.counts["received"] < chan["delivered"] and time.monotonic() < deadline:
      accepted += robot.recv(timeout_s=0.1)
    seqs = [m.seq for m in accepted]
    assert seqs == sorted(set(seqs))
    assert all(m.body.wrist_target_rad == sent[m.seq] for m in accepted)
    rc = robot.counts
    assert rc["received"] == chan["delivered"] == chan["sent"] - chan["lost"] + chan["duplicated"]
    lost, extra = chan["lost"], chan["duplicated"]
    assert chan["sent"] == 500 == rc["accepted"] + robot.receiver.dropped + lost - extra
    assert rc["duplicate"] + rc["out_of_order"] > 0 and rc["bad_crc"] + rc["short"] > 0
