"""The tilt model (``deploy.slide``): its Coulomb slide against closed forms, a fine independent
integration and the real MuJoCo contact of the simulated robot's twin.

Feedback comes every 20 ms (the robot's control tick) and detections every third tick (15 fps),
as the deployment loop delivers them; nothing here depends on training.
"""

import csv
import math

import numpy as np
import pytest

from regrasp_mjx.config import EnvConfig
from regrasp_mjx.deploy import slide
from regrasp_mjx.sim import RegraspSim

G = slide.G_MM_S2


def _fine_slide(theta_fn, mu, t_end, dt=1e-5, mu_slide=None):
  """The object's position (mm) on ``theta_fn``'s wrist at ``t_end``: Euler at 10 us, written
  apart from the model (at rest while |tan| <= mu, then sliding against ``mu_slide``, or
  ``mu``; one direction)."""
  y = v = 0.0
  for k in range(int(round(t_end / dt))):
    th = theta_fn((k + 0.5) * dt)
    drive = -G * math.sin(th)
    if v == 0.0 and abs(drive) <= mu * G * math.cos(th):
      continue
    fric = (mu if mu_slide is None else mu_slide) * G * math.cos(th)
    d = math.copysign(1.0, v if v != 0.0 else drive)
    v_new = v + (drive - d * fric) * dt
    if v != 0.0 and v_new * v < 0:
      v_new = 0.0
    y += 0.5 * (v + v_new) * dt
    v = v_new
  return y


def _ramp(t):
  return -0.4 * t  # the policy's tilt rate, towards +y slides


def _feed(model, t_end, mu, every=3, noise=0.0, seed=0, upto=math.inf, mu_slide=None):
  """Ramp feedback every 20 ms to ``t_end``; a detection every ``every`` ticks until ``upto``."""
  rng = np.random.default_rng(seed)
  for k in range(int(round(t_end / 0.02)) + 1):
    t = 0.02 * k
    model.add_tilt(t, _ramp(t))
    if k % every == 0 and t <= upto:
      y = _fine_slide(_ramp, mu, t, dt=1e-4, mu_slide=mu_slide)
      model.add_detection(t, y + noise * rng.normal())


def test_advance_matches_the_closed_forms():
  # Level palm: a slide at 100 mm/s stops after v^2 / (2 mu g) and stays.
  s, v = slide.advance(0.0, 100.0, 0.0, 1.0, 0.3)
  assert (s, v) == pytest.approx((100.0**2 / (2 * 0.3 * G), 0.0))
  # Past the friction angle, from rest: s = a h^2 / 2 with a = g (sin - mu cos), downhill (-y).
  a = G * (math.sin(0.4) - 0.3 * math.cos(0.4))
  assert slide.advance(0.0, 0.0, 0.4, 0.1, 0.3) == pytest.approx((-0.5 * a * 0.01, -a * 0.1))
  # Below it: rest stays rest; a slide uphill stops, then rests (the drive cannot beat friction).
  assert slide.advance(5.0, 0.0, 0.2, 1.0, 0.3) == (5.0, 0.0)
  s, v = slide.advance(0.0, 50.0, 0.2, 1.0, 0.3)
  assert v == 0.0 and 0 < s < 50.0**2 / (2 * 0.3 * G * math.cos(0.2))
  # Static 0.375, sliding 0.3: at tan 0.34 a rest stays, a slide goes on accelerating; past
  # 0.375 a rest breaks away against the sliding friction.
  th = math.atan(0.34)
  assert slide.advance(0.0, 0.0, th, 1.0, 0.375, 0.3) == (0.0, 0.0)
  a = G * (math.sin(th) - 0.3 * math.cos(th))
  assert slide.advance(0.0, -10.0, th, 0.1, 0.375, 0.3) == pytest.approx(
    (-1.0 - 0.5 * a * 0.01, -10.0 - a * 0.1)
  )
  a = G * (math.sin(0.4) - 0.3 * math.cos(0.4))
  assert slide.advance(0.0, 0.0, 0.4, 0.1, 0.375, 0.3) == pytest.approx((-0.5 * a * 0.01, -a * 0.1))
  np.testing.assert_allclose(slide.ratio_grid(1.2), [1.0, 1.05, 1.1, 1.15, 1.2])
  with pytest.raises(ValueError, match="max_ratio must be in"):
    slide.ratio_grid(0.5)


def test_the_fit_finds_the_friction_and_predicts_the_object_now():
  model = slide.SlideModel(noise_mm=0.05)
  mu = 0.3  # breaks away at atan(0.3) / 0.4 = 0.73 s
  # The camera is 0.1 s late: detections up to 0.9 s, the wrist's feedback up to 1.0 s.
  _feed(model, 1.0, mu, noise=0.05, upto=0.9)
  assert model.identified() == pytest.approx(mu, abs=0.004)
  i = model.fit()
  pos, vel = model.predict(i, 1.0, _ramp(1.0), 1.0)
  truth = _fine_slide(_ramp, mu, 1.0)
  assert truth > 10.0  # it slid towards +y, as a negative angle makes it
  assert pos == pytest.approx(truth, abs=0.3)
  assert vel > 0
  # Held at 1.0 s's angle for 0.15 s: against the same hold integrated apart.
  held = _fine_slide(lambda t: _ramp(min(t, 1.0)), mu, 1.15)
  assert model.predict(i, 1.0, _ramp(1.0), 1.15)[0] == pytest.approx(held, abs=0.5)


def test_static_above_sliding_friction_is_fitted_and_one_friction_cannot_fit_it():
  # Static 0.375, sliding 0.3 (ratio 1.25): the object breaks away at atan(0.375) / 0.4 =
  # 0.90 s and jumps ahead. With ratios up to 1.5 the fit finds both, and 0.1 s past the last
  # detection its prediction was 1.9 mm behind over the 22.6 mm travelled since (seeds 0-3);
  # one friction settled between the two (0.338) and fell 7.1 mm behind.
  truth = _fine_slide(_ramp, 0.375, 1.15, mu_slide=0.3)
  travel = truth - _fine_slide(_ramp, 0.375, 1.05, mu_slide=0.3)
  two = slide.SlideModel(noise_mm=0.05, ratios=slide.ratio_grid(1.5))
  _feed(two, 1.15, 0.375, noise=0.05, upto=1.05, mu_slide=0.3)
  i = two.identified_index()
  assert two.mus[i] == pytest.approx(0.375, abs=0.006)
  assert two.mus_slide[i] == pytest.approx(0.3, abs=0.012) and two.ratio[i] > 1.1
  pos = two.predict(two.fit(), 1.15, _ramp(1.15), 1.15)[0]
  assert pos == pytest.approx(truth, abs=0.1 * travel + 0.3)
  one = slide.SlideModel(noise_mm=0.05)
  _feed(one, 1.15, 0.375, noise=0.05, upto=1.05, mu_slide=0.3)
  assert 0.3 < one.identified() < 0.375
  assert one.predict(one.fit(), 1.15, _ramp(1.15), 1.15)[0] < truth - 0.25 * travel  # behind
  # A prior with its ratio, before any detection shows the slide.
  blind = slide.SlideModel(noise_mm=0.05, ratios=slide.ratio_grid(1.5))
  _feed(blind, 1.0, 0.375, upto=0.85, mu_slide=0.3)
  assert blind.identified() is None
  i = blind.fit(prior=0.375, prior_ratio=1.25)
  assert (blind.mus[i], blind.ratio[i]) == (pytest.approx(0.375, abs=0.002), 1.25)
  pos, _ = blind.predict(i, 1.0, _ramp(1.0), 1.0)
  assert pos == pytest.approx(_fine_slide(_ramp, 0.375, 1.0, mu_slide=0.3), abs=0.3)
  with pytest.raises(ValueError, match="ratios must be static over sliding"):
    slide.SlideModel(ratios=[0.8])


def test_an_object_seen_only_at_rest_takes_the_prior_it_allows():
  model = slide.SlideModel(noise_mm=0.05)
  # Detections to 0.6 s (0.24 rad, tan 0.245), all at rest: the friction is at least about that.
  _feed(model, 0.7, 0.3, upto=0.6)
  assert model.identified() is None
  assert math.tan(0.2) < model.lower_bound() <= math.tan(0.24) + 0.01
  assert model.fit() is None  # no prior: nothing says when it will move
  assert model.fit(prior=0.2) is None  # it would have moved by 0.5 s under 0.2
  i = model.fit(prior=0.3)
  assert model.mus[i] == pytest.approx(0.3)
  # Blind: 0.25 s past the last detection, the prior's prediction against the truth.
  for t in np.arange(0.72, 1.001, 0.02):
    model.add_tilt(float(t), _ramp(float(t)))
  pos, _ = model.predict(i, 1.0, _ramp(1.0), 1.0)
  assert pos == pytest.approx(_fine_slide(_ramp, 0.3, 1.0), abs=0.3)


def test_late_detections_wait_for_the_wrist_and_old_feedback_is_ignored():
  model = slide.SlideModel()
  model.add_tilt(0.0, 0.0)
  model.add_detection(0.05, 1.0)  # newer than the wrist's history: pending
  assert model.n == 0
  model.add_tilt(0.04, 0.0)
  model.add_tilt(0.03, 0.5)  # reordered: older than the last sample
  model.add_tilt(0.06, math.nan)
  assert model.n == 0 and model.t_last == 0.04
  model.add_tilt(0.06, 0.0)
  assert model.n == 1 and model.rest_mm(0) == pytest.approx(1.0)
  with pytest.raises(ValueError, match="noise_mm must be finite and > 0"):
    slide.SlideModel(noise_mm=0.0)


@pytest.mark.parametrize("mu", [0.2, 0.4])
def test_the_twins_real_contact_fits_its_friction(mu):
  """MuJoCo's soft contact (the C twin, the simulated robot's physics) against the model: the
  wrist ramps at 0.4 rad/s; the fit from 15 fps detections is within 0.01 of the asset's
  friction, and 0.1 s after the last detection the prediction is within 5 % (plus 0.3 mm) of
  the object's travel since. The model fell behind the contact by 0.4-4.4 % of that travel
  (mu 0.2, 0.3 and 0.4, detections to 25 or 40 mm: 0.1-1.7 mm over 27-50 mm)."""
  sim = RegraspSim(EnvConfig(friction_range=(mu, mu)))
  sim.reset(goal_mm=1000.0)
  model = slide.SlideModel()
  t_break = math.atan(mu) / 0.4
  ys = []
  for k in range(200):
    t = 0.02 * k
    model.add_tilt(t, sim.wrist_rad)
    ys.append(sim.object_mm)
    if k % 3 == 0 and abs(ys[-1]) < 40.0:
      last, y_last = t, ys[-1]
      model.add_detection(t, ys[-1])
    if t > last + 0.1 and t > t_break:
      break
    sim.set_wrist_target(_ramp(t + 0.02))
    sim.step(None)
  assert ys[-1] > 10.0  # slid
  assert model.identified() == pytest.approx(mu, abs=0.01)
  pos, _ = model.predict(model.fit(), t, sim.wrist_rad, t)
  assert pos == pytest.approx(ys[-1], abs=0.05 * (ys[-1] - y_last) + 0.3)


def test_fit_log_reads_a_controllers_log_and_prints_the_friction(tmp_path, capsys):
  # The ramp's trial as a controller's --log rows: feedback 4 ms old, frames 100 ms late, each
  # frame's detection 0.05 mm off (1 sd); the second trial never slides before its grip, so it
  # only bounds the friction.
  path = tmp_path / "log.csv"
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, slide.LOG_NEEDS)
    w.writeheader()
    for trial, mu in ((0, 0.3), (1, 0.6)):
      for k in range(60):
        t = 0.02 * k
        frame = max(0, int((t - 0.1) * 15 + 1e-9))  # the newest frame that has arrived
        seen = frame / 15
        noise = 0.05 * np.random.default_rng([trial, frame]).normal()
        w.writerow(
          {
            "trial": trial,
            "t_s": t,
            "phase": "approach" if t < 1.1 else "grip",
            "wrist_rad": _ramp(t - 0.004),
            "feedback_age_s": 0.004,
            "marker_mm": _fine_slide(_ramp, mu, seen, dt=1e-4) + noise if t >= 0.1 else "nan",
            "marker_age_s": t - seen if t >= 0.1 else "inf",
          }
        )
  fits = slide.fit_log(path)
  assert fits[0]["friction"] == pytest.approx(0.3, abs=0.004) and fits[0]["rms_mm"] < 0.1
  assert fits[0]["breakaway_rad"] == pytest.approx(math.atan(fits[0]["friction"]))
  assert fits[1]["friction"] is None and 0.4 < fits[1]["lower_bound"] < 0.6
  assert slide.main([str(path)]) == 0
  out = capsys.readouterr().out
  assert "1 of 2 trials pinned it" in out and "--slide-friction 0.30" in out
  assert "trial 1: not seen moving before the grip" in out
  # The noise, from the one trial's residuals (16 degrees of freedom): 0.05 mm, give or take.
  noise = slide.pooled_noise_mm(fits)
  assert fits[0]["detections"] == 18 and 0.03 < noise < 0.08
  assert noise == pytest.approx(math.sqrt(fits[0]["sse_mm2"] / 16))
  # With the static ratio fitted too, three parameters: 15 degrees of freedom.
  three = slide.fit_log(path, ratio_max=1.5)
  assert [f["parameters"] for f in three] == [3, 3] and [f["parameters"] for f in fits] == [2, 2]
  assert slide.pooled_noise_mm(three) == pytest.approx(math.sqrt(three[0]["sse_mm2"] / 15))
  assert f"--slide-noise-mm {noise:.3f}\n" in out
  assert slide.main([str(path), "--noise-mm", "0.01"]) == 0
  assert "above the --noise-mm 0.01 assumed" in capsys.readouterr().out
  # One friction by default; with --ratio-max the static one and the sliding one apart.
  assert fits[0]["ratio"] == 1.0 and fits[0]["sliding"] == fits[0]["friction"]
  assert fits[0]["direction"] == 1.0 and fits[1]["direction"] is None  # the ramp slides to +y
  # A wrist 0.06 rad off level: 0.3 seems 0.366 one way and 0.236 the other.
  off, mu = slide.level_offset(math.tan(math.atan(0.3) + 0.06), math.tan(math.atan(0.3) - 0.06))
  assert (off, mu) == (pytest.approx(0.06), pytest.approx(0.3))
  assert slide.main([str(path), "--ratio-max", "1.5"]) == 0
  out = capsys.readouterr().out
  assert "trial 0: friction 0.3" in out and ", sliding 0." in out and "--slide-ratio 1." in out
