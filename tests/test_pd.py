"""PD law, watchdog and safety filter of ``regrasp_mjx.deploy.pd``, on hand-computed numbers."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from regrasp_mjx.deploy import pd
from regrasp_mjx.deploy import protocol as p

LIM = p.WRIST_LIMIT_RAD


def test_pd_law_hand_computed():
  c = pd.PDController(kp=0.1, kd=0.005, dt=0.02, max_rate_rad_s=5.0)  # max step 5 * 0.02 = 0.1
  # step 1: e = 0.5 - 0 = 0.5; P = 0.05; no derivative on the first step -> u = 0.05
  out = c.step(0.5, 0.0)
  assert out.command_rad == pytest.approx(0.05) and out.velocity_rad_s == pytest.approx(2.5)
  # step 2: y = 0.04, e = 0.46; P = 0.046; D = -0.005 * (0.04 - 0) / 0.02 = -0.01
  # step = 0.036 -> u = 0.076, v = 0.036 / 0.02 = 1.8
  out = c.step(0.5, 0.04)
  assert out.command_rad == pytest.approx(0.076) and out.velocity_rad_s == pytest.approx(1.8)


def test_derivative_uses_the_samples_times():
  # Feedback at half the tick rate (each angle seen on two ticks, 0.04 s apart, the wrist moving
  # at 1 rad/s): with its times the rate is 1 rad/s on every tick; over the tick's dt it read
  # 0 on one tick and 2 rad/s on the next.
  kw = dict(kp=0.0, kd=0.01, dt=0.02, max_rate_rad_s=10.0)
  timed, untimed = pd.PDController(**kw), pd.PDController(**kw)
  samples = [(0.0, 0.0), (0.0, 0.0), (0.04, 0.04), (0.04, 0.04), (0.08, 0.08), (0.08, 0.08)]
  got_t = [timed.step(0.0, y, t_angle=t).velocity_rad_s for t, y in samples]
  got_u = [untimed.step(0.0, y).velocity_rad_s for _, y in samples]
  # v = step / dt with step = -kd * rate: -0.5 * rate
  assert got_t == pytest.approx([0.0, 0.0, -0.5, -0.5, -0.5, -0.5])
  assert got_u == pytest.approx([0.0, 0.0, -1.0, 0.0, -1.0, 0.0])
  # an older sample is not a new one; pause() forgets the rate; the rate is bounded
  assert timed.step(0.0, 0.0, t_angle=0.01).velocity_rad_s == pytest.approx(-0.5)
  timed.pause()
  assert timed.step(0.04, 0.04, t_angle=0.1).velocity_rad_s == 0.0
  # 0.5 rad in 5e-324 s is an infinite rate, which times kd = 0 was NaN: it is bounded first
  fresh = pd.PDController(kp=0.1, dt=0.02, max_rate_rad_s=10.0)
  fresh.step(0.0, 0.0, t_angle=0.0)
  assert fresh.step(0.5, 0.5, t_angle=5e-324).command_rad == pytest.approx(0.2)
  with pytest.raises(ValueError, match="t_angle=nan must be finite or None"):
    timed.step(0.0, 0.0, t_angle=math.nan)


def test_safety_filter_passes_the_feedback_times():
  c = pd.PDController(kp=0.0, kd=0.01, dt=0.02, max_rate_rad_s=10.0)
  f = pd.SafetyFilter(c, pd.Watchdog(hold_s=0.1, stop_s=0.5))
  for i, (t_fb, y) in enumerate([(0.0, 0.0), (0.0, 0.0), (0.04, 0.04), (0.04, 0.04)]):
    out = f.step(
      i * 0.02, target_rad=0.0, grip=0.0, angle_rad=y, t_feedback=t_fb, t_marker=i * 0.02
    )
  assert out.mode is pd.Mode.RUN and out.velocity_rad_s == pytest.approx(-0.5)
  # A clock-offset estimate that moves between two samples moves t_feedback, not the robot's own
  # times (t_angle), which the derivative takes.
  c = pd.PDController(kp=0.0, kd=0.01, dt=0.02, max_rate_rad_s=10.0)
  f = pd.SafetyFilter(c, pd.Watchdog(hold_s=0.1, stop_s=0.5))
  for i, (t_fb, t_robot, y) in enumerate([(0.0, 5.0, 0.0), (0.03, 5.04, 0.04)]):
    out = f.step(
      i * 0.02,
      target_rad=0.0,
      grip=0.0,
      angle_rad=y,
      t_feedback=t_fb,
      t_angle=t_robot,
      t_marker=i * 0.02,
    )
  assert out.velocity_rad_s == pytest.approx(-0.5)  # 1 rad/s over the robot's 0.04 s, not 0.03


def test_pd_rate_and_position_limits():
  c = pd.PDController(kp=0.1, dt=0.01, max_rate_rad_s=1.0)  # max step 0.01 rad
  # e = 0.8: P = 0.08, clipped to the 0.01 rad step -> u = 0.01, v = 1.0 rad/s
  assert c.step(0.8, 0.0) == pytest.approx((0.01, 1.0))
  # a target beyond the limit is clipped to 0.88 first: e = 0.88 - 0.875 = 0.005, P = 0.0005
  c.reset()  # a new start: the command's own rate counts from the previous command
  assert c.step(5.0, 0.875).command_rad == pytest.approx(0.8755)
  # measured overshoot beyond the limit: the command is pulled back inside
  out = c.step(0.88, 0.9)
  assert out.command_rad == LIM and out.velocity_rad_s == pytest.approx((LIM - 0.9) / 0.01)


def test_a_jumping_angle_does_not_carry_the_command():
  # One glitched feedback sample (0.6 rad, the wrist at 0.1) sent 0.56 rad before: 23 rad/s.
  c = pd.PDController(kp=0.1, dt=0.02, max_rate_rad_s=2.0)  # max step 0.04 rad
  got = [c.step(0.1, y).command_rad for y in (0.1, 0.1, 0.6, 0.1, 0.1)]
  assert got == pytest.approx([0.1, 0.1, 0.14, 0.1, 0.1])
  assert max(abs(b - a) for a, b in zip(got, got[1:], strict=False)) <= 0.04 + 1e-12


def test_pd_paper_gain_converges_without_overshoot():
  # Kp = 0.1 and a wrist that reaches each command: the error shrinks by 0.9 per step
  c = pd.PDController(dt=0.02, max_rate_rad_s=10.0)
  y = 0.0
  for _ in range(10):
    y = c.step(0.3, y).command_rad
  assert y == pytest.approx(0.3 * (1 - 0.9**10))


def test_pd_rejects_bad_settings_and_inputs():
  with pytest.raises(ValueError, match="dt=0 must be finite and > 0"):
    pd.PDController(dt=0, max_rate_rad_s=1.0)
  with pytest.raises(ValueError, match="limit_rad=1.0 must be in"):
    pd.PDController(dt=0.01, max_rate_rad_s=1.0, limit_rad=1.0)
  with pytest.raises(ValueError, match="PD inputs must be finite"):
    pd.PDController(dt=0.01, max_rate_rad_s=1.0).step(math.nan, 0.0)
  with pytest.raises(ValueError, match="angle_rad=4.0"):
    pd.PDController(dt=0.01, max_rate_rad_s=1.0).step(0.0, 4.0)


def test_pi_law_hand_computed_and_clamped():
  c = pd.PDController(kp=0.1, ki=2.0, i_limit_rad=0.03, dt=0.02, max_rate_rad_s=10.0)
  # step 1: e = 0.5; I = 2 * 0.5 * 0.02 = 0.02; step = 0.05 + 0.02 = 0.07 -> u = 0.07
  assert c.step(0.5, 0.0).command_rad == pytest.approx(0.07)
  assert c.integral_rad == pytest.approx(0.02)
  # step 2: y = 0.05, e = 0.45; I = 0.02 + 2 * 0.45 * 0.02 = 0.038, clamped to 0.03;
  # step = 0.045 + 0.03 = 0.075 -> u = 0.125
  assert c.step(0.5, 0.05).command_rad == pytest.approx(0.125)
  assert c.integral_rad == pytest.approx(0.03)
  c.pause()  # forgets the derivative memory only
  assert c.integral_rad == pytest.approx(0.03)
  c.reset()
  assert c.integral_rad == 0.0


def test_pi_does_not_wind_up_while_saturated():
  c = pd.PDController(kp=0.1, ki=2.0, dt=0.02, max_rate_rad_s=2.5)  # max step 0.05 rad
  # e = 0.8: P = 0.08 alone exceeds the 0.05 step, so the integral is not accumulated
  for _ in range(20):
    assert c.step(0.8, 0.0).command_rad == pytest.approx(0.05)
  assert c.integral_rad == 0.0
  # at the position limit: y = 0.875, r = 0.88, e = 0.005; I would be 200 * 0.005 * 0.02 = 0.02,
  # step 0.0005 + 0.02 = 0.0205, u = 0.8955 beyond the limit: clipped to 0.88, I stays 0
  c = pd.PDController(kp=0.1, ki=200.0, dt=0.02, max_rate_rad_s=10.0)
  assert c.step(0.88, 0.875).command_rad == LIM and c.integral_rad == 0.0
  # unsaturated, the error accumulates
  c = pd.PDController(kp=0.1, ki=2.0, dt=0.02, max_rate_rad_s=10.0)
  c.step(0.5, 0.4)  # e = 0.1: I = 2 * 0.1 * 0.02 = 0.004, u = 0.414, inside: kept
  assert c.integral_rad == pytest.approx(0.004)


def test_integral_removes_the_servo_sag():
  # A position servo that settles delta short of its command under a load (the simulated
  # robot's wrist): y_next = u - delta. The P law's fixed point: kp (r - y) = delta, so the
  # error stays delta / kp = 0.02 / 0.1 = 0.2 rad. The integral takes delta over: error -> 0.
  delta, r = 0.02, 0.0
  for ki, expected_error in ((0.0, 0.2), (2.0, 0.0)):
    c = pd.PDController(kp=0.1, ki=ki, dt=0.02, max_rate_rad_s=10.0)
    y = 0.45  # the wrist after a grip, tilted; the load pulls it away from level (y grows)
    for _ in range(500):
      y = c.step(r, y).command_rad + delta
    assert abs(r - y) == pytest.approx(expected_error, abs=1e-3), ki
  with pytest.raises(ValueError, match="ki=-1 must be finite and >= 0"):
    pd.PDController(ki=-1, dt=0.02, max_rate_rad_s=1.0)


def test_hold_freezes_the_integral():
  c = pd.PDController(kp=0.1, ki=2.0, dt=0.01, max_rate_rad_s=2.0)
  f = pd.SafetyFilter(c, pd.Watchdog(hold_s=0.1, stop_s=0.5))
  _tick(f, 0.0, target=0.01, angle=0.0)  # e = 0.01: I = 2 * 0.01 * 0.01 = 0.0002
  assert c.integral_rad == pytest.approx(0.0002)
  out = _tick(f, 0.15, target=0.01, angle=0.0, t_fb=0.0)  # feedback late: HOLD
  assert out.mode is pd.Mode.HOLD and c.integral_rad == pytest.approx(0.0002)
  out = _tick(f, 0.16, target=0.01, angle=0.0)  # RUN again: accumulates from where it was
  assert out.mode is pd.Mode.RUN and c.integral_rad == pytest.approx(0.0004)


def _filter(hold_s=0.1, stop_s=0.5):
  c = pd.PDController(kp=0.1, dt=0.01, max_rate_rad_s=2.0)
  return pd.SafetyFilter(c, pd.Watchdog(hold_s=hold_s, stop_s=stop_s))


def _tick(f, now, target=0.5, angle=0.0, t_fb=None, t_mk=None, grip=1.0, fault=False):
  t_fb = now if t_fb is None else t_fb
  t_mk = now if t_mk is None else t_mk
  return f.step(
    now, target_rad=target, grip=grip, angle_rad=angle, t_feedback=t_fb, t_marker=t_mk, fault=fault
  )


def test_hold_when_feedback_or_marker_is_late():
  f = _filter()
  out = _tick(f, 0.0)
  assert out.mode is pd.Mode.RUN and out.wrist_target_rad == pytest.approx(0.02)  # rate limit
  out = _tick(f, 0.05, angle=0.02, t_fb=0.0)  # feedback 50 ms old: still fresh
  assert out.mode is pd.Mode.RUN and out.wrist_target_rad == pytest.approx(0.04)
  out = _tick(f, 0.15, angle=0.03, t_fb=0.0)  # 150 ms old > hold_s: hold the last safe target
  assert out == (pd.Mode.HOLD, pytest.approx(0.04), 0.0, 1.0)
  out = _tick(f, 0.16, angle=0.04, t_mk=0.0)  # fresh feedback, marker 160 ms old
  assert out.mode is pd.Mode.HOLD and out.wrist_target_rad == pytest.approx(0.04)
  out = _tick(f, 0.17, angle=0.04)  # both fresh again: RUN resumes from the measured angle
  assert out.mode is pd.Mode.RUN and out.wrist_target_rad == pytest.approx(0.06)
  assert f.counts["hold"] == 1 and f.counts["late:feedback"] == 1 and f.counts["stop"] == 0
  assert out.to_command() == p.Command(pytest.approx(0.06), 1.0, stop=False)


def test_stop_latches_until_reset():
  f = _filter()
  _tick(f, 0.0)
  for i in range(1, 60):  # feedback stops arriving at t = 0
    out = _tick(f, i * 0.01, t_fb=0.0)
    expected = pd.Mode.RUN if i <= 10 else pd.Mode.HOLD if i <= 50 else pd.Mode.STOP
    assert out.mode is expected, (i, out)
  assert out.stop and out.wrist_target_rad == pytest.approx(0.02) and out.velocity_rad_s == 0.0
  assert f.watchdog.stop_reason == "feedback"
  # feedback comes back: still stopped, and the stop flag goes on the wire
  for i in range(60, 80):
    out = _tick(f, i * 0.01, angle=0.02)
    assert out.mode is pd.Mode.STOP
  assert out.to_command() == p.Command(pytest.approx(0.02), 1.0, stop=True)
  f.reset(0.8)
  out = _tick(f, 0.81, angle=0.02)
  assert out.mode is pd.Mode.RUN and out.wrist_target_rad == pytest.approx(0.04)
  assert f.counts["stop"] == 1 and f.counts["reset"] == 1 and f.counts["stopped:feedback"] == 1


def test_fault_stops_at_once():
  f = _filter()
  _tick(f, 0.0)
  assert _tick(f, 0.01, fault=True).mode is pd.Mode.STOP
  assert _tick(f, 0.02).mode is pd.Mode.STOP and f.watchdog.stop_reason == "fault"


def test_startup_without_feedback():
  f = _filter()
  # no angle has ever been known: nothing may be sent (not even a hold target) ...
  out = f.step(0.0, target_rad=0.5, grip=0.0, angle_rad=math.nan, t_feedback=None, t_marker=0.0)
  assert out == (pd.Mode.HOLD, None, 0.0, 0.0) and out.to_command() is None
  # ... until the link has had stop_s to come up; then STOP, which can always be sent
  out = f.step(0.6, target_rad=0.5, grip=0.0, angle_rad=math.nan, t_feedback=None, t_marker=0.6)
  assert out.mode is pd.Mode.STOP and out.to_command() == p.Command(0.0, 0.0, stop=True)


def test_bad_inputs_are_refused_or_clamped():
  f = _filter()
  _tick(f, 0.0)  # last safe target 0.02
  assert _tick(f, 0.01, target=math.nan).mode is pd.Mode.HOLD
  assert _tick(f, 0.02, angle=math.inf).wrist_target_rad == pytest.approx(0.02)
  assert _tick(f, 0.025, angle=1e308).mode is pd.Mode.HOLD  # finite but no wrist angle
  assert _tick(f, 0.03, grip=math.nan).mode is pd.Mode.HOLD
  out = _tick(f, 0.04, target=-3.0, angle=0.0, grip=2.0)  # finite: clamped, and RUN
  # -0.02 from the angle, but the command moves at most 0.02 from the last one (0.02)
  assert out.mode is pd.Mode.RUN and out.grip == 1.0 and out.wrist_target_rad == 0.0
  c = f.counts
  assert (c["bad_target"], c["bad_feedback"], c["bad_grip"]) == (1, 2, 1)
  assert (c["clamped_target"], c["clamped_grip"]) == (1, 1)
  # a policy that keeps emitting NaN is stopped after stop_s
  for i in range(5, 70):
    out = _tick(f, i * 0.01, target=math.nan)
  assert out.mode is pd.Mode.STOP and f.watchdog.stop_reason == "target"


def test_watchdog_validates_settings():
  with pytest.raises(ValueError, match="need 0 < hold_s < stop_s, got hold_s=0.5, stop_s=0.1"):
    pd.Watchdog(hold_s=0.5, stop_s=0.1)


weird = st.one_of(
  st.floats(allow_nan=True, allow_infinity=True),
  st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.88, -0.88, 0.0]),
)
times = st.one_of(st.none(), st.just(math.nan), st.floats(-1.0, 2.0))


@settings(max_examples=300)
@given(st.lists(st.tuples(weird, weird, weird, times, times, st.booleans()), max_size=40))
def test_no_input_gives_a_bad_command(ticks):
  f = _filter()
  for i, (target, grip, angle, t_fb, t_mk, fault) in enumerate(ticks):
    now = i * 0.01
    out = f.step(
      now,
      target_rad=target,
      grip=grip,
      angle_rad=angle,
      t_feedback=t_fb,
      t_marker=t_mk,
      fault=fault and i % 7 == 6,
    )
    assert math.isfinite(out.velocity_rad_s) and 0.0 <= out.grip <= 1.0
    if out.wrist_target_rad is not None:
      assert math.isfinite(out.wrist_target_rad) and abs(out.wrist_target_rad) <= LIM
    cmd = out.to_command()
    if cmd is not None:
      assert isinstance(p.decode(p.encode(cmd, i, now)), p.Message)  # always valid on the wire
    if i % 10 == 9:
      f.reset(now)
