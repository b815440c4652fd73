"""The closed deployment loop: controller, simulated robot and teleoperation over loopback UDP.

The controller and the simulated robot talk over real sockets on 127.0.0.1 (ephemeral ports),
in one process (the robot on a thread) or as two processes through their CLIs. A hand-built
policy (``run.save_tilt_policy``) stands in for a trained one, so nothing here depends on
training. Every loop is bounded in count and in time; trials are shortened.

What must hold whatever the link does (1 %, 10 %, 50 % loss with duplicates, reordering, bit
flips and truncation on both directions): every datagram the controller sends is a valid,
finite, in-range message; it steps the policy and sends PD commands only on feedback and
marker younger than its hold time and otherwise repeats its last safe command; silence or a
lost marker makes it hold, then stop within its stop time, and stay stopped.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import pathlib
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time

import cv2
import mujoco
import numpy as np
import pytest

from regrasp_mjx import demos, expert
from regrasp_mjx.config import EnvConfig
from regrasp_mjx.deploy import link, protocol, run, simrobot, slide, teleop
from regrasp_mjx.deploy import synthetic as S
from regrasp_mjx.deploy.calibrate import CameraCalibration
from regrasp_mjx.deploy.policy import load_policy
from regrasp_mjx.sim import RegraspSim

REPO = pathlib.Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
# The predictive grip (over the measured latency plus the fingers' 0.15 s) is what makes the
# hand-built policy succeed at 30 fps / 30 ms; short return timeouts keep trials short (the P
# law never fully returns).
FAST = dict(grip_lead_s=0.15, return_timeout_s=0.3, stop_linger_s=0.3)
# The learnt-lead loop tests: the accel rule from a 0.125 s lead, learning at full gain.
LEARN_FROM_0125 = {**FAST, "grip_lead_s": 0.125, "grip_model": "accel", "grip_lead_gain": 1.0}


@pytest.fixture(scope="module")
def tilt_path(tmp_path_factory):
  return run.save_tilt_policy(tmp_path_factory.mktemp("policy") / "tilt.npz")


@pytest.fixture(scope="module")
def tilt(tilt_path):
  return load_policy(tilt_path)


class Tap:
  """A socket wrapper that keeps a copy of every datagram sent through it."""

  def __init__(self, sock):
    self.sock, self.sent = sock, []

  def sendto(self, data, address, /):
    self.sent.append(bytes(data))
    return self.sock.sendto(data, address)

  def __getattr__(self, name):
    return getattr(self.sock, name)


@contextlib.contextmanager
def serving(**kw):
  """A SimRobot serving on a thread (at most 60 s), stopped and closed on exit."""
  robot = simrobot.SimRobot(kw.pop("cfg", simrobot.SimRobotConfig()), **kw)
  th = threading.Thread(target=robot.serve, kwargs={"duration_s": 60.0}, daemon=True)
  th.start()
  try:
    yield robot
  finally:
    robot.stop()
    th.join(timeout=10)
    robot.close()
    assert not th.is_alive()


@contextlib.contextmanager
def controller(robot, policy, cfg, impairments=None, seed=0, calibration=None, camera=None):
  """A Controller talking to ``robot`` (its estimator on ``calibration``, by default the robot
  camera's; its frames from ``camera``, by default the robot's stream); yields (controller,
  tap, log rows)."""
  clock = robot.clock
  taps = []

  def wrap(raw):
    s = raw if impairments is None else link.LossySocket(raw, impairments, seed, clock)
    taps.append(Tap(s))
    return taps[-1]

  rx = protocol.Receiver(
    cfg.hold_s,
    types=[protocol.MsgType.FEEDBACK, protocol.MsgType.ACK],
    clock_offset_s=0.0,
    clock=clock,
  )
  rows = []
  cam = camera or run.UdpFrameSource(robot.camera_address, clock=clock)
  ep = link.UdpEndpoint(peer=robot.address, receiver=rx, wrap=wrap, clock=clock)
  est = run.MarkerSetup.from_scene(robot.scene).estimator(calibration or robot.camera)
  try:
    yield run.Controller(policy, ep, cam, est, cfg, clock=clock, log=rows.append), taps[0], rows
  finally:
    ep.close()
    cam.close()


def assert_only_valid_messages(sent):
  """Every datagram decodes; COMMANDs are finite and within the hand's range."""
  assert sent
  for data in sent:
    msg = protocol.decode(data)
    assert isinstance(msg, protocol.Message), msg
    if msg.type is protocol.MsgType.COMMAND:
      c = msg.body
      assert math.isfinite(c.wrist_target_rad) and abs(c.wrist_target_rad) <= 0.88
      assert math.isfinite(c.grip) and 0.0 <= c.grip <= 1.0
    else:
      assert msg.type is protocol.MsgType.RESET


def assert_fresh_or_holding(rows, cfg):
  """RUN only on fresh data; HOLD repeats the last RUN command exactly."""
  last = None
  for r in rows:
    if r["mode"] == "run":
      assert r["feedback_age_s"] <= cfg.hold_s and r["marker_age_s"] <= cfg.hold_s, r
      last = r["command_rad"]
    elif r["mode"] == "hold" and last is not None:
      assert r["command_rad"] == last, r
    if r["action"] >= 0:  # the policy stepped: on fresh data only
      assert r["feedback_age_s"] <= cfg.hold_s and r["marker_age_s"] <= cfg.hold_s, r


# ---------------------------------------------------------------------------------------------
# Pieces.


def test_frame_datagrams_round_trip_and_reject_damage():
  img = simrobot.Renderer(simrobot.S.HandScene(), simrobot.S.realsense_like_camera()).render(5.0)
  body = run.encode_frame(img, 7, 12.5)
  data = run.stamp_frame(body, 12.6)
  assert len(data) <= run.MAX_DATAGRAM
  seq, t_cap, t_send, jpeg = run.parse_frame(data)
  assert (seq, t_cap, t_send) == (7, 12.5, 12.6)
  flipped = bytearray(data)
  flipped[100] ^= 0x10
  assert run.parse_frame(bytes(flipped)) == "bad_crc"
  assert run.parse_frame(data[:-5]) == "bad_length"
  assert run.parse_frame(data[:10]) == "short"
  assert run.parse_frame(b"XXXX" + data[4:]) == "bad_magic"
  # A client returns only the newest frame of a burst and never an older one afterwards.
  with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as server:
    server.bind(("127.0.0.1", 0))
    src = run.UdpFrameSource(server.getsockname())
    try:
      src.subscribe()
      sub, client = server.recvfrom(64)
      assert sub == run.SUBSCRIBE
      for t in (3.0, 1.0, 2.0):
        server.sendto(run.stamp_frame(run.encode_frame(img, int(t), t), t), client)
      server.sendto(bytes(flipped), client)
      select.select([src], [], [], 2.0)
      time.sleep(0.05)
      f = src.poll()
      assert f is not None and f.t_capture == 3.0 and f.image.shape == img.shape
      assert np.abs(f.image.astype(int) - img).mean() < 3  # JPEG at quality 85
      server.sendto(run.stamp_frame(run.encode_frame(img, 9, 2.5), 2.5), client)
      time.sleep(0.05)
      assert src.poll() is None
      assert src.counts["bad_crc"] == 1 and src.counts["old"] == 3
      # A newer, valid frame from another sender is dropped: only the server feeds the loop.
      with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as other:
        other.bind(("127.0.0.1", 0))
        other.sendto(run.stamp_frame(run.encode_frame(img, 10, 9.0), 9.0), client)
        time.sleep(0.05)
        assert src.poll() is None and src.counts["foreign"] == 1
      server.sendto(run.stamp_frame(run.encode_frame(img, 11, 9.5), 9.5), client)
      time.sleep(0.05)
      f = src.poll()
      assert f is not None and f.t_capture == 9.5 and src.counts["accepted"] == 2
    finally:
      src.close()


def test_frame_client_drops_future_and_undecodable_frames():
  # A frame stamped 11 days ahead would stay the newest for good (every later one "old"), and a
  # JPEG whose header claims 65,500 x 65,500 pixels makes cv2.imdecode raise, not return None:
  # both are dropped and counted, and the stream goes on.
  img = np.zeros((48, 64), np.uint8)
  ok, jpeg = cv2.imencode(".jpg", img)
  huge = bytearray(jpeg.tobytes())
  sof = huge.find(b"\xff\xc0")
  huge[sof + 5 : sof + 9] = (65500).to_bytes(2, "big") * 2
  head = bytearray(run.encode_frame(img, 2, 99.0)[: run.FRAME_HEADER.size])
  head[-4:] = len(huge).to_bytes(4, "little")
  bomb = run.stamp_frame(bytes(head) + bytes(huge), 99.0)
  assert not isinstance(run.parse_frame(bomb), str)  # well-formed: magic, length and CRC hold
  with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as server:
    server.bind(("127.0.0.1", 0))
    src = run.UdpFrameSource(server.getsockname(), clock=lambda: 100.0)
    try:
      src.subscribe()
      _, client = server.recvfrom(64)
      for data in (run.stamp_frame(run.encode_frame(img, 1, 100.0 + 1e6), 100.0), bomb):
        server.sendto(data, client)
        select.select([src], [], [], 2.0)
        time.sleep(0.05)
        assert src.poll() is None
      assert src.counts["future"] == 1 and src.counts["decode_error"] == 1
      server.sendto(run.stamp_frame(run.encode_frame(img, 3, 99.5), 99.5), client)
      select.select([src], [], [], 2.0)
      time.sleep(0.05)
      f = src.poll()
      assert f is not None and f.seq == 3 and src.counts["accepted"] == 1
    finally:
      src.close()


def test_an_exposure_samples_the_slide_over_its_shutter_time():
  # The robot renders a 20 ms exposure at evenly spaced instants of the 20 ms before its end,
  # about one per 0.5 mm of travel, read from the physics it stepped; a still object gives one.
  cfg = simrobot.SimRobotConfig(exposure_s=0.02)
  with contextlib.closing(simrobot.SimRobot(cfg, camera_bind=None)) as robot:
    sim, t0 = robot.sim, robot._t_phys
    assert robot._exposed_positions(t0) == ([sim.object_mm], None)
    sim.d.qpos[sim.ids.wrist_qpos] = sim.d.ctrl[sim.ids.wrist_act] = 0.6  # well past stiction
    mujoco.mj_forward(sim.m, sim.d)
    trace = []
    for i in range(1, 101):  # 0.4 s in 4 ms substeps: the object slides
      robot._advance_to(t0 + i * 0.004)
      trace.append((robot._t_phys, sim.object_mm))
    t = robot._t_phys
    ys, weights = robot._exposed_positions(t)
    assert weights is None  # a global shutter
    ts_, ys_ = np.array(trace).T
    span = abs(np.interp(t, ts_, ys_) - np.interp(t - 0.02, ts_, ys_))
    assert span > 2.0  # sliding, so several instants
    assert len(ys) == min(simrobot.EXPOSURE_MAX_SAMPLES, math.ceil(span / 0.5) + 1)
    k = len(ys)
    expect = np.interp(t - 0.02 + (np.arange(k) + 0.5) * 0.02 / k, ts_, ys_)
    np.testing.assert_allclose(ys, expect, atol=1e-9)
  with pytest.raises(ValueError, match="shorter than the frame period"):
    simrobot.SimRobotConfig(exposure_s=0.04)


def _tilt_to(robot, theta: float, seconds: float) -> np.ndarray:
  """Ramps the wrist's servo target to ``theta`` at 0.5 rad/s (a jump would jolt the object
  loose), holds it, and steps ``seconds`` in all: times, object positions (mm) and wrist
  angles, every substep."""
  sim = robot.sim
  t0, start, trace = robot._t_phys, float(sim.d.ctrl[sim.ids.wrist_act]), []
  for i in range(1, round(seconds / 0.004) + 1):
    step = math.copysign(min(abs(theta - start), 0.5 * 0.004 * i), theta - start)
    sim.d.ctrl[sim.ids.wrist_act] = start + step
    robot._advance_to(t0 + i * 0.004)
    trace.append((robot._t_phys, sim.object_mm, sim.wrist_rad))
  return np.array(trace).T


def test_static_friction_holds_the_object_until_breakaway_then_the_sliding_one_drives_it():
  # Static friction 1.25 x the sliding 0.3: the object sticks at tan(theta) 0.34, where one
  # coefficient of 0.3 lets it slide; past 0.375 it breaks away and accelerates as the sliding
  # friction says, g (sin - 0.3 cos), not as the static one would.
  g = 9810.0
  for ratio, slides in ((1.0, True), (1.25, False)):
    cfg = simrobot.SimRobotConfig(static_friction_ratio=ratio)
    with contextlib.closing(simrobot.SimRobot(cfg, camera_bind=None)) as robot:
      _, ys, _ = _tilt_to(robot, math.atan(0.34), 1.0)
      assert (abs(ys[-1] - ys[0]) > 5.0) == slides, (ratio, ys[-1] - ys[0])
      if ratio == 1.0:
        continue
      assert robot.sim.m.geom_friction[robot.sim.ids.object_geoms[0], 0] == pytest.approx(0.375)
      ts, ys, ws = _tilt_to(robot, math.atan(0.42), 0.6)
      moving = np.flatnonzero(abs(ys - ys[0]) > 0.5)
      assert moving.size and robot.sim.m.geom_friction[robot.sim.ids.object_geoms[0], 0] == 0.3
      k = moving[0]
      acc = np.polyfit(ts[k:] - ts[k], ys[k:], 2)[0] * 2
      theta = float(np.mean(ws[k:]))
      expect = -g * (math.sin(theta) - 0.3 * math.cos(theta))
      assert acc == pytest.approx(expect, rel=0.1), (acc, expect)
  with pytest.raises(
    ValueError, match=r"static_friction_ratio must be a finite number in \[1, 3\], got 0.9"
  ):
    simrobot.SimRobotConfig(static_friction_ratio=0.9)


def test_a_wrist_offset_shifts_what_the_encoder_reports_and_where_commands_go():
  # The encoder's zero 0.05 rad off level: FEEDBACK reads the palm's angle minus it, and a
  # COMMAND's 0.1 rad puts the palm's servo target at 0.15 rad.
  cfg = simrobot.SimRobotConfig(wrist_offset_rad=0.05)
  with (
    contextlib.closing(simrobot.SimRobot(cfg, camera_bind=None)) as robot,
    socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer,
  ):
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(5.0)
    robot.link.peer = peer.getsockname()
    sim, t = robot.sim, robot._t_phys
    robot._command, robot._armed, robot._t_command = protocol.Command(0.1, 0.0), True, t
    robot._tick(t)
    assert sim.d.ctrl[sim.ids.wrist_act] == pytest.approx(0.15)
    msg = protocol.decode(peer.recv(2048))
    assert msg.body.wrist_angle_rad == pytest.approx(sim.wrist_rad - 0.05)
  with pytest.raises(ValueError, match=r"wrist_offset_rad must be a finite number in \[-0.2"):
    simrobot.SimRobotConfig(wrist_offset_rad=0.3)


def test_a_rolling_shutter_sees_the_marker_at_its_row_and_the_controller_times_it_there():
  # 30 ms from the top row to the bottom one: the robot renders instants over the readout and
  # weighs them per row, stamps the frame at the middle row, and the controller's
  # detection_time moves each detection to its marker's row. The marker rides in the upper half
  # of this camera's image (rows 30-280 of 480), so it was seen before the stamp, and at 300
  # mm/s its position at the stamp is 1-3 mm off (measured -1.72 mm on average over -50..50
  # mm, bench/experiments/motion_blur.py), at its row's time within 0.3 mm.
  e, r = 0.01, 0.03  # a row's opening overlaps the previous frame's readout, as sensors do
  cfg = simrobot.SimRobotConfig(exposure_s=e, readout_s=r)
  with contextlib.closing(simrobot.SimRobot(cfg, camera_bind=None)) as robot:
    sim, t0 = robot.sim, robot._t_phys
    assert robot._exposed_positions(t0) == ([sim.object_mm], None)  # still: one instant
    sim.d.qpos[sim.ids.wrist_qpos] = sim.d.ctrl[sim.ids.wrist_act] = 0.6
    mujoco.mj_forward(sim.m, sim.d)
    robot._advance_to(t0 + 0.4)
    t = robot._t_phys
    ys, w = robot._exposed_positions(t)
    ts_, ys_ = np.array(robot._history).T
    times = simrobot.shutter_times(t, e, r, abs(np.ptp(ys_[ts_ >= t - e - r])))
    assert len(ys) == len(times) > 2 and w.shape == (480, len(ys))
    np.testing.assert_allclose(ys, np.interp(times, ts_, ys_), atol=1e-9)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    assert times[0] == pytest.approx(t - e - r) and times[-1] == t
  assert simrobot.capture_time(1.0, e, r) == pytest.approx(1.0 - 0.015 - 0.005)
  with pytest.raises(ValueError, match="readout_s 0.04 must be shorter than the frame period"):
    simrobot.SimRobotConfig(readout_s=0.04)
  scene = S.HandScene()
  renderer = simrobot.Renderer(scene, S.realsense_like_camera(), seed=1)
  est = run.MarkerSetup.from_scene(scene).estimator(renderer.camera)
  stamp, v = simrobot.capture_time(0.0, e, r), 300.0
  for y in (-20.0, 10.0, 40.0):
    times, w = simrobot.shutter(0.0, e, r, v * (e + r), 480)
    img = renderer.render(list(y + v * (times - stamp)), row_weights=w)
    mk = est.estimate(img)
    frame = run.Frame(img, stamp, 0, 0.0)
    t_seen = run.detection_time(frame, mk, r)
    assert mk.detected and t_seen < stamp - 0.004, (y, t_seen)
    assert abs(mk.position_mm - (y + v * (t_seen - stamp))) < 0.3, (y, mk.position_mm, t_seen)
    assert abs(mk.position_mm - y) > 1.0
    assert run.detection_time(frame, mk, 0.0) == stamp


class _ManualClock:
  """A clock a test sets by hand."""

  def __init__(self, t: float):
    self.t = t

  def __call__(self) -> float:
    return self.t


def _wait_readable(sock) -> None:
  assert select.select([sock], [], [], 2.0)[0], "no datagram within 2 s"


def test_a_late_tick_takes_no_command_sent_after_its_time():
  # The robot's loop renders frames in the thread that runs the ticks, so a tick can run a few
  # milliseconds after its time. A COMMAND sent in between takes effect from the next tick on:
  # before the fix the late tick applied it, so the grip (and every other command; 18-35 % of
  # them at real time, up to 59 ms early) reached the physics before it was sent, and trials
  # with a slower-rendered exposure ended gripped short.
  clock = _ManualClock(10.0)
  with contextlib.closing(simrobot.SimRobot(camera_bind=None, clock=clock)) as robot:
    with contextlib.closing(link.UdpEndpoint(peer=robot.address, clock=clock)) as ctl:
      target0, tick = robot._target, robot._next_tick
      clock.t = tick - 0.002  # sent before the tick's time: the tick takes it
      ctl.send(protocol.Command(0.2))
      clock.t = tick + 0.005  # the loop is 5 ms late and sees the next one as well,
      ctl.send(protocol.Command(0.3, grip=1.0))  # sent after the tick's time
      _wait_readable(robot.link.socket)
      for _ in range(200):  # both datagrams, however the loopback paces them
        robot._receive(clock.t)
        if len(robot._inbox) == 2:
          break
        time.sleep(0.005)
      robot._tick(tick)
      assert (robot._target, robot._grip) == (0.2, False), target0
      robot._tick(tick + robot.env_cfg.ctrl_dt)
      assert (robot._target, robot._grip) == (0.3, True)


def test_a_frame_shows_the_physics_at_its_stamp():
  # The physics moves in whole 4 ms substeps; a frame due between two of them ends at the
  # earlier one and is stamped and sent from there (stamped at its due time, a frame without an
  # exposure showed the object 2 ms stale on average, -0.3 mm at the slide's speeds).
  clock = _ManualClock(5.0)
  cfg = simrobot.SimRobotConfig(camera_latency_s=0.03)
  with contextlib.closing(simrobot.SimRobot(cfg, clock=clock)) as robot:
    robot._subscribers[("127.0.0.1", 9)] = clock.t
    t0 = robot._t_phys
    robot._expose(t0 + 0.0061, clock.t)
    assert robot._t_phys == pytest.approx(t0 + 0.004)
    due, body = robot._pending_frames[-1]
    t_capture = run.FRAME_HEADER.unpack_from(body)[4]
    assert t_capture == robot._t_phys and due == pytest.approx(robot._t_phys + 0.03)


def test_tilt_policy_steers_to_its_tilt(tilt):
  pol = tilt
  # w* = -clip(k e, +-0.34), k = 0.34 / 40 mm. Level wrist, goal +40: w* = -0.34, so tilt
  # negative (action 2); goal -40: positive (1); at w* (within 0.005 rad): hold (0).
  assert pol.act([0.0, 0.0, 40.0, 40.0]) == 2
  assert pol.act([0.0, 0.0, -40.0, 40.0]) == 1
  assert pol.act([-0.338, 0.0, 40.0, 40.0]) == 0
  # e = 20 mm: w* = -0.17; at -0.34 the wrist is too far, so back (1).
  assert pol.act([-0.34, 20.0, 40.0, 20.0]) == 1


def test_observation_follows_the_policy_layout():
  obs = run.observation_fn(["goal_pos_mm", "distance_mm", "wrist_angle_rad", "object_vel_mm_s"])
  np.testing.assert_array_equal(obs(0.1, 30.0, 40.0, -5.0, 0.2), [40.0, 10.0, 0.1, -5.0])
  with pytest.raises(ValueError, match="friction"):
    run.observation_fn(["wrist_angle_rad", "friction"])


def test_motion_fit_and_prediction():
  # Samples of p = 5 + 40 t + 400 t^2 at 30 fps: velocity 120 mm/s and 800 mm/s^2 at t = 0.1.
  t = [0.0, 1 / 30, 2 / 30, 0.1]
  v, a = run.fit_motion(t, [5 + 40 * x + 400 * x * x for x in t])
  assert v == pytest.approx(120.0) and a == pytest.approx(800.0)
  assert run.fit_motion(t[:2], [0.0, 1.0]) == (pytest.approx(30.0), 0.0)
  assert run.fit_motion(t[:1], [3.0]) == (0.0, 0.0)
  # A jump no slide can make (a 50 mm step inside 33 ms): the acceleration is clamped to g.
  assert run.fit_motion(t, [0.0, 0.0, 0.0, 50.0])[1] == run.MAX_ACC_MM_S2
  mk = run._Marker(10.0, 0.0, 50.0, 100.0, -1000.0)
  assert run.predict_mm(mk, 0.2, "velocity") == pytest.approx(20.0)  # the two-frame velocity
  # Decelerating from 100 mm/s at 1000 mm/s^2 stops after 0.1 s, 5 mm on, and stays there.
  assert run.predict_mm(mk, 0.05, "accel") == pytest.approx(10.0 + 5.0 - 1.25)
  assert run.predict_mm(mk, 0.3, "accel") == pytest.approx(15.0)
  assert run.predict_mm(mk._replace(acc_mm_s2=600.0), 0.1, "accel") == pytest.approx(23.0)
  with pytest.raises(ValueError, match="grip_model must be one of velocity, accel"):
    run.ControllerConfig(grip_model="quadratic")
  with pytest.raises(ValueError, match="fit_frames must be an integer >= 3"):
    run.ControllerConfig(fit_frames=2)
  # The speed is predict_mm's derivative: a central difference of it, then the stop.
  for model, h in (("velocity", 0.2), ("accel", 0.05), ("accel", 0.3)):
    d = (run.predict_mm(mk, h + 1e-6, model) - run.predict_mm(mk, h - 1e-6, model)) / 2e-6
    assert run.speed_mm_s(mk, h, model) == pytest.approx(d, abs=1e-3), (model, h)
  assert run.speed_mm_s(mk, 0.3, "accel") == 0.0


def test_the_lead_learns_from_where_the_object_ended():
  # 15 mm past the goal at 300 mm/s: the grip came 50 ms late, and gain 0.5 adds half of it.
  assert run.adapt_lead(0.15, 15.0, 300.0, 0.5) == pytest.approx(0.175)
  assert run.adapt_lead(0.2, -6.0, 120.0, 0.5) == pytest.approx(0.175)  # short: earlier
  assert run.adapt_lead(0.15, 60.0, 100.0, 1.0) == pytest.approx(0.15 + run.GRIP_LEAD_STEP_S)
  assert run.adapt_lead(run.GRIP_LEAD_MAX_S - 0.02, 9.0, 100.0, 1.0) == run.GRIP_LEAD_MAX_S
  assert run.adapt_lead(0.03, -9.0, 100.0, 1.0) == run.GRIP_LEAD_MIN_S
  # Nothing to learn from: no gain, a slow object, no final estimate, no speed.
  for offset, speed, gain in ((15.0, 300.0, 0.0), (15.0, 19.0, 0.5), (math.nan, 300.0, 0.5)):
    assert run.adapt_lead(0.15, offset, speed, gain) == 0.15
  assert run.adapt_lead(0.15, 15.0, math.nan, 0.5) == 0.15
  with pytest.raises(ValueError, match=r"grip_lead_gain must be in \[0, 1\], got 1.5"):
    run.ControllerConfig(grip_lead_s=0.15, grip_lead_gain=1.5)
  with pytest.raises(ValueError, match="grip_lead_gain needs a first lead, grip_lead_s > 0"):
    run.ControllerConfig(grip_lead_gain=0.5)
  with pytest.raises(ValueError, match="grip_lead_gain must be finite and >= 0, got -0.5"):
    run.ControllerConfig(grip_lead_s=0.15, grip_lead_gain=-0.5)
  with pytest.raises(
    ValueError, match=r"grip_lead_s must be in 0.02-1.5 s to be learnt .* got 2.0 "
  ):
    run.ControllerConfig(grip_lead_s=2.0, grip_lead_gain=0.5)
  run.ControllerConfig(grip_lead_s=2.0)  # a fixed lead is the user's to choose


def _number_fields(cls):
  return [f.name for f in dataclasses.fields(cls) if isinstance(f.default, float)]


@pytest.mark.parametrize("cls", [run.ControllerConfig, simrobot.SimRobotConfig])
def test_configs_refuse_non_finite_numbers(cls):
  # NaN passes every "x < 0" check: each float field must refuse it, and infinity too (a NaN
  # return timeout never expires; a NaN noise sigma turned the camera's noise off).
  names = _number_fields(cls)
  assert {"return_timeout_s", "noise_sigma"} & set(names)  # the scan found the fields
  for name in names:
    for bad in (math.nan, math.inf):
      with pytest.raises(ValueError, match=f"{name} must be (a )?finite"):
        cls(**{name: bad})
  cls(clock_offset_s=-0.25)  # an offset may be negative: the robot's clock runs ahead
  cls(clock_offset_s=None)


def test_marker_setup_file_fields_are_checked(tmp_path):
  good = run.MarkerSetup.from_scene(simrobot.S.HandScene())
  path = good.save(tmp_path / "marker.json")
  assert run.MarkerSetup.load(path) == good
  obj = json.loads(path.read_text())
  # JSON integers where floats belong, and an integral float id, are the same setup.
  path.write_text(json.dumps({**obj, "marker_size_mm": 50, "marker_id": 7.0}))
  loaded = run.MarkerSetup.load(path)
  assert (loaded.marker_size_mm, loaded.marker_id) == (50.0, 7)
  assert type(loaded.marker_size_mm) is float and type(loaded.marker_id) is int
  row = obj["palm_from_camera"][0]
  for field, value, want in [
    ("marker_size_mm", "50", "marker_size_mm must be a finite number > 0 (mm), got '50'"),
    ("marker_size_mm", None, "marker_size_mm must be a finite number > 0 (mm), got None"),
    ("marker_size_mm", -5, "marker_size_mm must be a finite number > 0"),
    ("marker_id", None, "marker_id must be an integer >= 0, got None"),
    ("marker_id", True, "marker_id must be an integer >= 0, got True"),
    ("marker_id", 7.5, "marker_id must be an integer >= 0, got 7.5"),
    ("kind", "barcode", "kind must be 'aruco' or 'qr'"),
    ("palm_from_camera", [row] * 3, "palm_from_camera must be 4 rows of 4 finite numbers"),
    ("palm_from_camera", [[*row[:3], None]] * 4, "palm_from_camera must be 4 rows of 4"),
    ("marker_offset_mm", [0, "55", 30], r"marker_offset_mm must be 3 finite numbers"),
    ("marker_size_mm", ..., "missing field marker_size_mm"),
  ]:
    broken = {k: v for k, v in obj.items() if k != field}
    if value is not ...:
      broken[field] = value
    path.write_text(json.dumps(broken))
    with pytest.raises(ValueError) as e:
      run.MarkerSetup.load(path)
    assert str(e.value).startswith(f"marker setup {path}: ") and want in str(e.value), e.value
  # The reference-marker mode: the camera's pose from a marker on the palm, not a fixed one.
  scene = simrobot.S.HandScene(reference_marker_id=3)
  ref = run.MarkerSetup.from_scene(scene)
  assert ref.palm_from_camera is None and ref.reference_marker_id == 3
  path = ref.save(tmp_path / "reference.json")
  obj = json.loads(path.read_text())
  assert "palm_from_camera" not in obj and obj["reference_size_mm"] == scene.reference_size_mm
  assert run.MarkerSetup.load(path) == ref
  both = "give exactly one of palm_from_camera (a fixed camera) and reference_marker_id"
  pose = obj["reference_T_palm_marker"]
  for changes, want in [
    ({"palm_from_camera": good.palm_from_camera}, both),
    (
      {"reference_marker_id": None, "reference_size_mm": None, "reference_T_palm_marker": None},
      both,
    ),
    ({"reference_size_mm": None}, "reference_size_mm must be a finite number > 0 (mm), got None"),
    ({"reference_marker_id": -1}, "reference_marker_id must be an integer >= 0, got -1"),
    ({"reference_T_palm_marker": pose[:3]}, "reference_T_palm_marker must be 4 rows of 4 finite"),
  ]:
    broken = {k: v for k, v in {**obj, **changes}.items() if v is not None}
    path.write_text(json.dumps(broken))
    with pytest.raises(ValueError) as e:
      run.MarkerSetup.load(path)
    assert str(e.value).startswith(f"marker setup {path}: ") and want in str(e.value), e.value
  # what only the estimator knows: the dictionary's ids, the reference's own id
  for changes, want in [
    ({"reference_marker_id": 50}, "reference_marker_id must be in [0, 49] (the ArUco dictionary"),
    ({"reference_marker_id": 7}, "the reference marker needs an id of its own"),
  ]:
    with pytest.raises(ValueError, match=re.escape(want)):
      dataclasses.replace(ref, **changes).estimator(simrobot.S.realsense_like_camera())


def test_log_columns_are_the_documented_ones():
  doc = (REPO / "docs" / "DEPLOY_LOOP.md").read_text()
  listed = doc.split("**Log** (`--log`, one row per tick): `", 1)[1].split("`", 1)[0]
  assert tuple(c.strip() for c in listed.split(",")) == run.LOG_COLUMNS


def test_a_failed_bind_leaks_no_socket():
  # The link binds first; the camera bind failing after it must close the link's socket.
  def open_fds():
    return len(os.listdir("/proc/self/fd"))

  before = open_fds()
  with pytest.raises(OSError, match="Cannot assign requested address") as e:
    simrobot.SimRobot(camera_bind=("10.255.255.1", 0))  # no address of this host
  # Counted while the traceback (and so the half-built robot) is alive: garbage collection
  # would close a leaked socket only later, as a long-running caller may never see.
  assert open_fds() == before, e.value


def test_quantized_actions_and_sources(tmp_path):
  # Glove 0.004 rad above the wrist target: below half a step, hold; 0.006: step up.
  assert teleop.quantize_action(0.104, 0.1) == 0
  assert teleop.quantize_action(0.106, 0.1) == 1
  assert teleop.quantize_action(0.0, 0.3) == 2
  sweep = teleop.sweep_source(0.4, 4.0)
  assert sweep(1.0) == pytest.approx((0.4, 0.0)) and sweep(3.0) == pytest.approx((-0.4, 0.0))
  assert sweep(4.1) is None
  p = tmp_path / "targets.csv"
  p.write_text("t_s,wrist_target_rad,grip\n0,0.0\n0.5,0.2,0\n1.0,0.3,1\n")
  src = teleop.csv_source(p)
  assert src(0.2) == (0.0, 0.0) and src(0.7) == (0.2, 0.0) and src(1.0) == (0.3, 1.0)
  assert src(1.01) is None
  p.write_text("0,0.1\n1,nan\n")
  with pytest.raises(ValueError, match="row 2"):
    teleop.csv_source(p)


def test_keyboard_source_without_a_tty():
  src = teleop.KeyboardSource(io.StringIO("ddxadgq"), step_rad=0.01)
  out = []
  for _ in range(1000):  # bounded; q ends it after 6 keys
    v = src(0.0)
    if v is None:
      break
    if v != (0.0, 0.0) and (not out or v != out[-1]):  # ticks before/between keys repeat
      out.append(v)
    time.sleep(0.001)
  keys = out
  assert keys == pytest.approx([(0.01, 0), (0.02, 0), (0.01, 0), (0.02, 0), (0.02, 1.0)])


# ---------------------------------------------------------------------------------------------
# Closed loop, one process.


@pytest.fixture(scope="module")
def gentle_tilt(tmp_path_factory):
  """A tilt policy 0.03 rad past the friction angle at mu 0.3 (0.29 rad), not 0.05."""
  return load_policy(
    run.save_tilt_policy(tmp_path_factory.mktemp("policy") / "gentle.npz", tilt_rad=0.32)
  )


@pytest.mark.parametrize(
  "model, lead, exposure_s, readout_s",
  [
    ("velocity", 0.27, 0.0, 0.0),
    ("accel", 0.15, 0.0, 0.0),
    ("accel", 0.15, 0.02, 0.0),
    ("accel", 0.15, 0.0, 0.03),
  ],
)
def test_clean_loop_grips_at_the_goal(gentle_tilt, model, lead, exposure_s, readout_s):
  # Lead 0.27 s and the gentler tilt gave final errors of 1.7-6.2 mm in 4 runs on the
  # loaded 2-core machine (lead 0.15 s with tilt 0.34 rad overshot by 12-16 mm in 2 of 3).
  # A real-time loop on two shared cores: it missed the 10 mm window once in a full suite
  # (gripped short at 29.6 mm) and once in 51 runs of this trial after it (2026-12-14), so it
  # gets up to 3 tries; every try must grip, and the other checks hold for the one that succeeded.
  # Why it varies (logged marker_vel_mm_s, 2026-12-14): the grip fires 0.27 s ahead while the
  # object accelerates through 60-110 mm/s; idle, 20 of 20 tries ended 0.3-7.7 mm from the goal;
  # beside one busy core, 11 of 12 (the object at the robot's grip 14.0-19.4 mm, the miss 10.6).
  # The accel model (lead 0.15 s, the fingers' closing time): 20 of 20 idle (0.2-7.3 mm),
  # 10 of 12 beside a busy core (both misses short, 10.1 and 11.8 mm). With a 20 ms exposure the
  # sliding marker smears (up to 5 px at 166 mm/s) and frames are stamped at its middle; with a
  # 30 ms rolling shutter the robot reads the rows one after another and the controller times
  # each detection at its marker's row. Those trials render more per frame, on the thread that
  # shares this process (and its GIL) with the controller, so they run at half real time (at
  # real time the 20 ms exposure missed all 3 tries once in a full run of this file, before the
  # robot stopped applying commands at ticks before their arrival).
  cfg = run.ControllerConfig(
    **{**FAST, "grip_lead_s": lead, "grip_model": model, "readout_s": readout_s}
  )
  robot_cfg = simrobot.SimRobotConfig(exposure_s=exposure_s, readout_s=readout_s)
  clock = run.ScaledClock(0.5 if exposure_s or readout_s else 1.0)
  tries = []
  for attempt in range(3):
    with (
      serving(cfg=robot_cfg, clock=clock) as robot,
      controller(robot, gentle_tilt, cfg) as (ctrl, tap, rows),
    ):
      s = ctrl.run_trial(40.0, seed=1, trial=attempt)
      robot.stop()
    truth = robot.trials[-1]
    assert s.outcome == "done" and s.gripped and truth.gripped, s.line()
    tries.append(s.line())
    if truth.success:
      break
  assert truth.success, (tries, truth)
  # The camera chain measures the truth: the object rests in the grip at the end. Within that
  # 1 mm the two can fall either side of the window's edge (truth 9.91 mm, estimate 10.12 mm
  # once in 30 runs of this file, 2026-12-20), so the verdicts agree only away from it.
  assert abs(s.final_error_mm - truth.final_error_mm) < 1.0
  if abs(truth.final_error_mm - cfg.grip_radius_mm) >= 1.0:
    assert s.success, (tries, truth)
  assert s.detected >= 0.95 * s.frames > 0
  assert sum(r["mode"] == "run" for r in rows) >= 0.8 * len(rows)
  lat = np.nanmedian([r["frame_latency_s"] for r in rows])
  # Configured 30 ms (and half the exposure and readout) plus rendering, transport and decoding.
  extra = (exposure_s + readout_s) / 2
  assert 0.03 + extra <= lat < 0.08 + extra, lat
  assert_only_valid_messages(tap.sent)
  assert_fresh_or_holding(rows, cfg)
  assert robot.counts["comm_timeouts"] == 0


def test_a_reference_marker_locates_the_camera(gentle_tilt, tmp_path):
  # The scene has a marker fixed on the palm, and the controller's setup (what simrobot
  # --reference-marker 3 --write-setup writes) finds the camera's pose from it in every frame.
  cfg = run.ControllerConfig(**{**FAST, "grip_lead_s": 0.15, "grip_model": "accel"})
  scene = simrobot.S.HandScene(reference_marker_id=3)
  with serving(scene=scene) as robot:
    _, marker = simrobot.write_setup(tmp_path, robot)
    setup = run.MarkerSetup.load(marker)
    assert setup.palm_from_camera is None and setup.reference_marker_id == 3
    with controller(robot, gentle_tilt, cfg) as (ctrl, tap, rows):
      s = ctrl.run_trial(40.0, seed=1, trial=0)
      robot.stop()
  truth = robot.trials[-1]
  assert s.outcome == "done" and s.gripped and truth.gripped, s.line()
  assert abs(s.final_error_mm - truth.final_error_mm) < 1.5, (s.line(), truth)
  assert s.detected >= 0.9 * s.frames > 0, s.line()
  assert_only_valid_messages(tap.sent)


def test_a_late_grip_lengthens_the_next_trials_lead(gentle_tilt):
  # The fingers start 50 ms after the command and the lead is 0.125 s: too short (the
  # measured window for this hand is 0.2-0.25 s, docs/DEPLOY_LOOP.md), so the first trial
  # grips late, and the second trial grips with the lead adapt_lead makes of the first's end.
  # 14 probes (2026-12-20): the first ended 7.5-20.2 mm past the goal. At 0.1 s the object slid
  # off the palm once in 40 runs, out of the camera's view (its last estimate 57 mm, truth 440).
  cfg = run.ControllerConfig(**LEARN_FROM_0125)
  robot_cfg = simrobot.SimRobotConfig(grip_latency_s=0.05)
  with (
    serving(cfg=robot_cfg) as robot,
    controller(robot, gentle_tilt, cfg) as (ctrl, tap, rows),
  ):
    first = ctrl.run_trial(40.0, seed=1, trial=0)
    second = ctrl.run_trial(40.0, seed=1, trial=1)
    robot.stop()
  truth = robot.trials[0]  # the robot logs a trial at the next RESET or at its stop
  assert first.outcome == "done" and second.outcome == "done", (first.line(), second.line())
  assert first.grip_lead_s == 0.125
  # The end it learns from is the camera's measurement of the truth, signed along the travel.
  assert abs(abs(first.final_offset_mm) - truth.final_error_mm) < 1.0, (first, truth)
  assert first.final_offset_mm > 0 and first.grip_speed_mm_s > run.MIN_GRIP_SPEED_MM_S, first
  assert second.grip_lead_s == run.adapt_lead(
    0.125, first.final_offset_mm, first.grip_speed_mm_s, 1.0
  )
  assert second.grip_lead_s > 0.125
  assert ctrl.grip_lead_s == run.adapt_lead(
    second.grip_lead_s, second.final_offset_mm, second.grip_speed_mm_s, 1.0
  )
  assert "lead 0.125 s" in first.line()
  assert_only_valid_messages(tap.sent)


def test_an_object_that_slid_off_after_the_grip_still_lengthens_the_lead(gentle_tilt):
  # The fingers start 1 s after the command: the object slides off the palm's end and out of
  # the camera's view, and the trial (its return given time enough) stops on the marker before
  # it ends. Its last estimate, past the goal, is a lower bound on how late the grip was, and
  # the lead learns from it (stopped trials taught nothing before: 9 of 30 stopped so in
  # bench/results/deploy_loop_adapt_15fps100ms_fit6_cap1.5_20261220b.json).
  cfg = run.ControllerConfig(**{**LEARN_FROM_0125, "return_timeout_s": 3.0})
  with (
    serving(cfg=simrobot.SimRobotConfig(grip_latency_s=1.0)) as robot,
    controller(robot, gentle_tilt, cfg) as (ctrl, tap, rows),
  ):
    s = ctrl.run_trial(40.0, seed=1, trial=0)
    robot.stop()
  assert s.outcome == "stopped" and s.stop_reason == "marker" and s.gripped, s.line()
  assert s.final_offset_mm > 0 and s.grip_speed_mm_s > run.MIN_GRIP_SPEED_MM_S, s
  assert robot.trials[0].final_error_mm > s.final_offset_mm + 50.0  # far past its last sighting
  assert robot.trials[0].left_palm and not robot.trials[0].success  # it fell off the palm
  assert ctrl.grip_lead_s == run.adapt_lead(0.125, s.final_offset_mm, s.grip_speed_mm_s, 1.0)
  assert ctrl.grip_lead_s > 0.125
  assert_only_valid_messages(tap.sent)


def test_the_tilt_model_grips_at_the_goal_behind_a_slow_late_camera(tilt, tmp_path):
  # 15 fps and 100 ms: a frame is 0.1-0.17 s old, and the object covers the goal's 40 mm in
  # about 0.3 s from its breakaway. The tilt model follows it from the wrist's feedback; its
  # friction comes from the first trial's detections (no prior), and with slide_learn the
  # second trial, the same way (+y), starts from what the first learnt; the other way has
  # learnt nothing yet.
  tilt_cfg = {"grip_model": "tilt", "hold_s": 0.25, "stop_s": 0.6, "slide_learn": True}
  cfg = run.ControllerConfig(**{**FAST, **tilt_cfg})
  robot_cfg = simrobot.SimRobotConfig(camera_fps=15.0, camera_latency_s=0.1)
  with (
    serving(cfg=robot_cfg) as robot,
    controller(robot, tilt, cfg) as (ctrl, tap, rows),
  ):
    first = ctrl.run_trial(40.0, seed=1, trial=0)
    second = ctrl.run_trial(35.0, seed=2, trial=1)
    robot.stop()
  for s, truth in zip((first, second), robot.trials, strict=True):
    assert s.outcome == "done" and truth.success, (s.line(), truth)
    assert s.slide_friction == pytest.approx(0.3, abs=0.01), s.line()
  assert ctrl.slide_priors == {1.0: (second.slide_friction, 1.0), -1.0: (None, 1.0)}
  assert f"friction {first.slide_friction:.3f}" in first.line()
  # In real time, every tick of the second trial's approach (from the learnt prior on), the
  # model's position matched what the camera saw at that time, frames that came 0.1 s later.
  all_rows, rows = rows, [r for r in rows if r["trial"] == 1]
  det = {(r["t_s"] - r["marker_age_s"], r["marker_mm"]) for r in rows if r["detected"]}
  t_det, p_det = (np.array(v) for v in zip(*sorted(det), strict=True))
  # (Before its first detection, and the first 0.1 s after it, the model may have no rest
  # position yet.)
  model = [(r["t_s"], r["slide_mm"]) for r in rows if r["phase"] == "approach"]
  errors = [
    abs(p - np.interp(t, t_det, p_det)) for t, p in model if t_det[0] + 0.1 <= t <= t_det[-1]
  ]
  assert len(errors) > 50 and max(errors) < 2.0, (len(errors), max(errors))
  assert_only_valid_messages(tap.sent)
  # The same trials' log, written as --log writes it, refitted offline: the friction again.
  log = run.CsvLog(tmp_path / "log.csv")
  for r in all_rows:
    log(r)
  log.close()
  fits = slide.fit_log(tmp_path / "log.csv")
  assert [f["trial"] for f in fits] == [0, 1]
  for f in fits:
    assert f["friction"] == pytest.approx(0.3, abs=0.01) and f["rms_mm"] < 0.5, f


@pytest.mark.parametrize("loss", [0.01, 0.1, 0.5])
def test_lossy_link_never_yields_a_bad_or_stale_command(tilt, loss):
  imp = link.Impairments(loss=loss, duplicate=0.1, reorder=0.1, corrupt=0.05, truncate=0.05)
  cfg = run.ControllerConfig(approach_timeout_s=1.5, **FAST)
  with serving(impairments=imp, seed=3) as robot:
    with controller(robot, tilt, cfg, impairments=imp, seed=4) as (ctrl, tap, rows):
      s = ctrl.run_trial(-40.0, seed=2, trial=0)
      fb = ctrl.link.receiver.counts
    robot.stop()
  assert s.outcome in ("done", "timeout"), s.line()  # never stopped: no 0.5 s gap, even at 50 %
  assert_only_valid_messages(tap.sent)
  assert_fresh_or_holding(rows, cfg)
  rc = robot.link.receiver.counts
  # The damage arrived and was rejected on both sides, never acted on.
  assert rc["bad_crc"] + rc["bad_magic"] + rc["bad_version"] + rc["short"] > 0
  assert fb["bad_crc"] + fb["bad_magic"] + fb["bad_version"] + fb["short"] > 0
  assert rc["duplicate"] > 0 and fb["duplicate"] + fb["out_of_order"] > 0


def test_silence_stops_within_stop_time_and_stays_stopped(tilt):
  cfg = run.ControllerConfig(hold_s=0.1, stop_s=0.3, **{**FAST, "stop_linger_s": 0.8})
  with serving() as robot, controller(robot, tilt, cfg) as (ctrl, tap, rows):
    mute = threading.Timer(0.7, lambda: setattr(robot, "feedback_enabled", False))
    unmute = threading.Timer(1.3, lambda: setattr(robot, "feedback_enabled", True))
    mute.start(), unmute.start()
    s = ctrl.run_trial(40.0, seed=1, trial=0)
    mute.cancel(), unmute.cancel()
  assert s.outcome == "stopped" and "feedback" in s.stop_reason, s.line()
  first_stop = next(i for i, r in enumerate(rows) if r["mode"] == "stop")
  first_fb = next(i for i, r in enumerate(rows) if math.isfinite(r["feedback_age_s"]))
  for r in rows[first_fb:first_stop]:
    if r["feedback_age_s"] > cfg.hold_s:
      assert r["mode"] == "hold"
    assert r["feedback_age_s"] <= cfg.stop_s
  # Stopped at the first tick past its stop time (a late tick on a loaded CPU is still that
  # tick), latched, and sent every tick after.
  assert cfg.stop_s < rows[first_stop]["feedback_age_s"] <= cfg.stop_s + 0.1
  after = rows[first_stop:]
  assert all(r["mode"] == "stop" and r["stop"] == 1 and r["sent"] == 1 for r in after)
  assert any(r["feedback_age_s"] <= cfg.hold_s for r in after)  # feedback resumed: still stopped
  assert_only_valid_messages(tap.sent)
  assert_fresh_or_holding(rows, cfg)
  assert robot._braking is not None  # the robot holds the wrist where the STOP found it


def test_lost_marker_holds_then_stops(tilt):
  cfg = run.ControllerConfig(hold_s=0.1, stop_s=0.3, **FAST)
  with serving() as robot, controller(robot, tilt, cfg) as (ctrl, tap, rows):
    hide = threading.Timer(0.7, lambda: setattr(robot, "marker_visible", False))
    hide.start()
    s = ctrl.run_trial(40.0, seed=1, trial=0)
    hide.cancel()
  assert s.outcome == "stopped" and s.stop_reason == "marker", s.line()
  modes = [r["mode"] for r in rows]
  seen = next(i for i, r in enumerate(rows) if math.isfinite(r["marker_age_s"]))
  first_hold = next(i for i in range(seen, len(rows)) if rows[i]["marker_age_s"] > cfg.hold_s)
  first_stop = modes.index("stop")
  assert modes[first_hold] == "hold" and first_hold < first_stop
  assert all(r["marker_age_s"] <= cfg.stop_s for r in rows[first_hold:first_stop])
  assert cfg.stop_s < rows[first_stop]["marker_age_s"] <= cfg.stop_s + 0.1
  assert set(modes[first_stop:]) == {"stop"}
  assert_fresh_or_holding(rows, cfg)


def test_refused_frames_are_named_in_the_trial_line(tilt):
  # A calibration for another resolution: the estimator refuses every frame, the trial stops on
  # the lost marker, and its line says why instead of only "marker 0/N frames".
  cfg = run.ControllerConfig(hold_s=0.1, stop_s=0.3, **FAST)
  with serving() as robot:
    w, h = robot.camera.image_size
    half = CameraCalibration(
      robot.camera.K * [[0.5], [0.5], [1]], robot.camera.dist, (w // 2, h // 2)
    )
    with controller(robot, tilt, cfg, calibration=half) as (ctrl, _, _):
      s = ctrl.run_trial(40.0, seed=1, trial=0)
  assert s.outcome == "stopped" and s.stop_reason == "marker" and s.detected == 0, s.line()
  assert s.bad_frames == s.frames > 0
  want = f"{s.frames} frames refused: frame is {w}x{h} but the calibration is for {w // 2}x{h // 2}"
  assert want in s.line(), s.line()


def test_frames_without_a_position_are_named_in_the_trial_line(tilt):
  # A calibration of the right size but twice the focal length (a wrong camera.json): the marker
  # is found in every frame, its pose is off the rail, and the line says so, where it said only
  # "marker 0/N frames" before.
  cfg = run.ControllerConfig(hold_s=0.1, stop_s=0.3, **FAST)
  with serving() as robot:
    w, h = robot.camera.image_size
    wrong = CameraCalibration(robot.camera.K * [[2.0], [2.0], [1]], robot.camera.dist, (w, h))
    with controller(robot, tilt, cfg, calibration=wrong) as (ctrl, _, _):
      s = ctrl.run_trial(40.0, seed=1, trial=0)
  assert s.outcome == "stopped" and s.stop_reason == "marker" and s.detected == 0, s.line()
  assert s.bad_frames == 0 and s.frames > 0
  assert f", missed: pose off the rail {s.frames} (last: pose off the rail (x " in s.line(), (
    s.line()
  )
  assert run.missed_reasons(
    {"no marker": (2, "no marker"), "marker too small": (5, "marker too small")}
  ) == ("marker too small 5, no marker 2")


def test_a_threaded_camera_is_processed_between_ticks(tilt, tmp_path):
  # A camera read on a thread (camera.open_source's sources) was polled only at each tick's
  # start; waiting for a tick, the controller now takes each newest frame within 5 ms.
  for i in range(6):
    cv2.imwrite(str(tmp_path / f"{i}.png"), np.full((480, 640, 3), 40 * i, np.uint8))
  with serving() as robot:
    cam = run.ThreadedSource(run.camera_lib.open_source(tmp_path), clock=robot.clock, fps=50.0)
    with controller(robot, tilt, run.ControllerConfig(**FAST), camera=cam) as (ctrl, _, _):
      ctrl._wait_until(robot.clock() + 0.5)  # one wait: no tick in it
  assert ctrl.counts["frames"] >= 5, ctrl.counts  # 0 before: the wait only slept
  assert ctrl._missed == {"no marker": (ctrl.counts["frames"], "no marker")}


def test_no_feedback_ever_sends_only_stop(tilt):
  """A robot that ACKs but never reports its wrist: no angle is ever known, so nothing but STOP
  may go out; the approach times out before the stop time (the return has no start angle)."""
  cfg = run.ControllerConfig(approach_timeout_s=0.2, **{**FAST, "return_timeout_s": 1.0})
  with serving() as robot, controller(robot, tilt, cfg) as (ctrl, tap, rows):
    robot.feedback_enabled = False
    s = ctrl.run_trial(40.0, seed=1, trial=0)
  assert s.outcome == "stopped" and "feedback" in s.stop_reason, s.line()
  cmds = [protocol.decode(d) for d in tap.sent]
  cmds = [m.body for m in cmds if m.type is protocol.MsgType.COMMAND]
  assert cmds and all(c.stop and c.wrist_target_rad == 0.0 for c in cmds)
  assert {r["phase"] for r in rows} >= {"return", "stopped"}
  assert_only_valid_messages(tap.sent)


def test_unreachable_goal_is_refused(tilt):
  with serving() as robot, controller(robot, tilt, run.ControllerConfig()) as (ctrl, _, _):
    s = ctrl.run_trial(150.0, seed=0, trial=0)
  assert s.outcome == "refused" and not s.success
  assert robot.counts["refused"] >= 1 and robot.counts["resets"] == 0


def test_malformed_frames_are_missed_not_fatal(tilt):
  class Junk:
    def __init__(self):
      self.frames = iter([np.zeros((10, 10, 4), np.uint8), np.zeros((480, 640), np.uint8)])

    def poll(self):
      f = next(self.frames, None)
      return None if f is None else run.Frame(f, time.monotonic(), 0, time.monotonic())

  with link.UdpEndpoint() as ep:
    est = run.MarkerSetup.from_scene(simrobot.S.HandScene()).estimator(
      simrobot.S.realsense_like_camera()
    )
    ctrl = run.Controller(tilt, ep, Junk(), est)
    ctrl._process_frames()
    ctrl._process_frames()
  assert ctrl.counts["bad_frames"] == 1 and ctrl.counts["frames"] == 2
  assert ctrl.counts["detected"] == 0 and ctrl._marker is None


# ---------------------------------------------------------------------------------------------
# Separate processes through the CLIs.


def _first_line(proc, timeout_s):
  ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
  assert ready, "no output from the process"
  return proc.stdout.readline()


def test_cli_controller_and_robot_processes(tmp_path, tilt_path):
  # docs/DEPLOY_LOOP.md's quick start: every output in folders that do not exist yet.
  setup, logs = tmp_path / "sim", tmp_path / "logs" / "today"
  robot = subprocess.Popen(
    [
      sys.executable,
      "-m",
      "regrasp_mjx.deploy.simrobot",
      "--port=0",
      "--camera-port=0",
      f"--write-setup={setup}",
      f"--trial-log={setup / 'truth.csv'}",
      "--duration-s=60",
    ],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
    env=ENV,
  )
  try:
    line = _first_line(robot, 30)
    parts = line.split()
    assert parts[:2] == ["simrobot:", "link"], line
    addr, cam = parts[2], parts[4]
    ctrl = subprocess.run(
      [
        sys.executable,
        "-m",
        "regrasp_mjx.deploy.run",
        f"--policy={tilt_path}",
        f"--robot={addr}",
        f"--camera=udp:{cam}",
        f"--calibration={setup / 'camera.json'}",
        f"--marker={setup / 'marker.json'}",
        "--trials=1",
        "--goals=-40",
        f"--log={logs / 'log.csv'}",
        f"--summary={logs / 'summary.jsonl'}",
        "--grip-lead-s=0.15",
        "--grip-model=accel",
        "--grip-lead-gain=0.25",
        "--return-timeout-s=0.3",
      ],
      capture_output=True,
      text=True,
      env=ENV,
      timeout=60,
    )
    assert ctrl.returncode == 0, ctrl.stderr
    assert "trial 0:" in ctrl.stdout, ctrl.stdout
  finally:
    robot.send_signal(signal.SIGTERM)
    out, err = robot.communicate(timeout=20)
  assert robot.returncode == 0, err
  assert "simrobot: 1 trials" in out, out
  with open(logs / "log.csv") as f:
    r = csv.DictReader(f)
    assert tuple(r.fieldnames) == run.LOG_COLUMNS
    rows = list(r)
  assert len(rows) > 50 and {row["trial"] for row in rows} == {"0"}
  summary = json.loads((logs / "summary.jsonl").read_text())
  with open(setup / "truth.csv") as f:
    truth = list(csv.DictReader(f))
  assert len(truth) == 1 and summary["outcome"] == "done" and truth[0]["gripped"] == "True"
  # The two processes agree: the controller's estimate of where the object ended is the truth.
  assert abs(summary["final_error_mm"] - float(truth[0]["final_error_mm"])) < 1.0
  # The lead it learnt from that trial, for the next one (--grip-lead-gain through the CLI).
  learnt = run.adapt_lead(0.15, summary["final_offset_mm"], summary["grip_speed_mm_s"], 0.25)
  assert summary["grip_lead_s"] == 0.15
  assert f"learnt lead {learnt:.3f} s" in ctrl.stdout, ctrl.stdout


def test_keyboard_cli_reads_a_pipe():
  sink_rx = protocol.Receiver(5.0, types=[protocol.MsgType.GLOVE])
  with link.UdpEndpoint(receiver=sink_rx) as sink:
    host, port = sink.address
    p = subprocess.run(
      [sys.executable, "-m", "regrasp_mjx.deploy.teleop", "keyboard", f"--robot={host}:{port}"],
      input="dddgq",
      capture_output=True,
      text=True,
      env=ENV,
      timeout=30,
    )
    assert p.returncode == 0, p.stderr
    got = sink.recv(1.0)
  seen = [(round(m.body.wrist_target_rad, 6), m.body.grip) for m in got]
  keys = [v for i, v in enumerate(seen) if v != (0.0, 0.0) and (i == 0 or v != seen[i - 1])]
  assert keys == [(0.01, 0.0), (0.02, 0.0), (0.03, 0.0), (0.03, 1.0)], seen


def test_ctrl_c_during_teleop_record_saves_the_kept_episodes(tmp_path):
  # Ctrl-C had ended the recorder with a KeyboardInterrupt traceback and nothing saved; now it
  # ends the recording and the episodes kept so far are written.
  out = tmp_path / "rec.npz"
  argv = [sys.executable, "-m", "regrasp_mjx.deploy.teleop", "record", "--out", str(out)]
  proc = subprocess.Popen(
    [*argv, "--episodes", "5", "--port", "0", "--timeout-s", "60"],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
    env=ENV,
  )
  try:
    host, port = proc.stdout.readline().split("listening ")[1].strip().rsplit(":", 1)
    with link.UdpEndpoint(peer=(host, int(port))) as glove:
      # Neutral starts an episode; a steady tilt slides the object off (or times out): one
      # episode kept within 3 s, then the interrupt.
      t0, line = time.monotonic(), ""
      while time.monotonic() < t0 + 30.0 and not line.startswith("episode 1:"):
        glove.send(protocol.Glove(0.0 if time.monotonic() < t0 + 0.3 else 0.3))
        if select.select([proc.stdout], [], [], 0.005)[0]:
          line = proc.stdout.readline()
      assert line.startswith("episode 1:"), line
      proc.send_signal(signal.SIGINT)
      rest, err = proc.communicate(timeout=30)
  finally:
    proc.kill()
  assert proc.returncode == 0 and "Traceback" not in err, err
  assert "interrupted: 1 of 5 episodes kept" in rest and f"wrote {out}: 1 episodes" in rest, rest
  assert demos.load(out).n_episodes == 1


# ---------------------------------------------------------------------------------------------
# Teleoperated demonstrations.


@pytest.mark.parametrize("offset_s", [3600.0, -3600.0])
def test_a_recorder_takes_a_glove_on_another_clock_with_an_estimated_offset(offset_s):
  # A glove on another machine stamps its packets with that machine's clock: the recorder's
  # fixed offset 0 (one host) drops every one as stale or from the future; --clock-offset-s auto
  # estimates the offset and takes them.
  for clock_offset_s, want in [(0.0, 0), (None, 5)]:
    with teleop.Recorder(EnvConfig(), clock_offset_s=clock_offset_s) as rec:
      with link.UdpEndpoint(peer=rec.address, clock=lambda: time.monotonic() + offset_s) as glove:
        for i in range(5):
          glove.send(protocol.Glove(0.01 * i))
          time.sleep(0.002)
        time.sleep(0.05)
        got = rec.link.recv(0.0)
    assert len(got) == want, (clock_offset_s, rec.link.counts)


@pytest.fixture(scope="module")
def teleop_recording(tmp_path_factory):
  """An operator (the scripted expert, watching the twin) streams GLOVE packets over UDP to a
  recorder; returns the saved file and what the recording saw."""
  cfg = EnvConfig()
  out = {}
  with teleop.Recorder(cfg, seed=5) as rec:
    th = threading.Thread(target=lambda: out.update(eps=rec.record(2, timeout_s=20.0)))
    t0 = time.monotonic()
    th.start()
    sim = rec.sim
    with link.UdpEndpoint(peer=rec.address) as glove:
      deadline = time.monotonic() + 25.0
      while th.is_alive() and time.monotonic() < deadline:
        target = 0.0
        if rec.recording:
          a = int(expert.expert_action(sim.object_mm, sim.goal_mm, sim.object_vel_mm_s))
          target = sim.wrist_target + (0.0, 0.01, -0.01)[a]
        glove.send(protocol.Glove(float(np.clip(target, -0.88, 0.88))))
        time.sleep(0.005)
      fed_back = len(glove.recv(0.0))
    th.join(timeout=5)
    elapsed = time.monotonic() - t0
  assert not th.is_alive()
  path = teleop.save_demos(tmp_path_factory.mktemp("teleop") / "teleop.npz", out["eps"], cfg)
  return {
    "path": path,
    "cfg": cfg,
    "ticks": rec.counts["ticks"],
    "elapsed": elapsed,
    "fed_back": fed_back,
  }


def test_teleoperated_demonstrations_validate_and_replay(teleop_recording):
  r = teleop_recording
  cfg = r["cfg"]
  # Real time: glove packets (every 5 ms) must not speed up the 20 ms ticks.
  assert r["ticks"] <= r["elapsed"] / cfg.ctrl_dt + 5, r
  d = demos.load(r["path"])  # validates again on the way in
  assert d.n_episodes == 2 and d.success.all()
  assert set(np.unique(d.actions)) <= {0, 1, 2} and (d.actions != 0).any()
  assert r["fed_back"] > 0  # the recorder answers the glove with FEEDBACK
  # Every recorded action is exactly what moved the wrist: replaying reproduces the episode.
  replay = RegraspSim(cfg, seed=0)
  start = 0
  for e, n in enumerate(d.episode_lengths):
    obs = replay.reset(float(d.goal_mm[e]), float(d.friction[e]), float(d.mass_g[e]))
    for t in range(int(n)):
      np.testing.assert_allclose(obs, d.obs[start + t], atol=1e-4)
      obs = replay.step(int(d.actions[start + t])).obs
    start += int(n)


def test_teleoperated_demonstrations_train_bc(teleop_recording, tmp_path):
  """One BC epoch on the recording (about 20 s, mostly compiling), then the deploy runtime
  loads the exported policy: glove -> demonstrations -> policy -> robot CPU."""
  from configs import tiny

  from regrasp_mjx import run as train_run

  # test_training's BC configuration (two seeds): the demonstrations are constants of BC's
  # update, which compiles apart from test_bc_learns_from_demos's; the evaluation is the suite's
  # shared program (conftest.gail_two_seeds), from the compilation cache.
  cfg = tiny("bc", seeds=2, epochs=1, demos=str(teleop_recording["path"]))
  train_run.train(cfg, tmp_path, progress=False, log=lambda *_: None)
  with open(tmp_path / "metrics.csv") as f:
    rows = list(csv.DictReader(f))
  loss = float(rows[-1]["bc/loss"])
  assert math.isfinite(loss) and loss < math.log(3), loss  # below a uniform policy's
  pol = load_policy(tmp_path / "policy.npz")
  assert pol.metadata["obs_names"] == list(EnvConfig().obs_names)
  assert pol.act(demos.load(teleop_recording["path"]).obs[0]) in (0, 1, 2)


def test_deploy_loop_modules_need_no_jax():
  code = """
import sys
import regrasp_mjx.deploy.run
assert "mujoco" not in sys.modules, "the controller must not need mujoco"
import regrasp_mjx.deploy.simrobot, regrasp_mjx.deploy.teleop
bad = [m for m in ("jax", "jaxlib", "flax", "optax", "brax") if m in sys.modules]
assert not bad, bad
print("ok")
"""
  r = subprocess.run(
    [sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=60
  )
  assert r.returncode == 0 and r.stdout.startswith("ok"), r.stderr
