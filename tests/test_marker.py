"""The marker estimator against synthetic frames with known poses.

Accuracy is asserted over the acceptance range (0.25-0.6 m, noise 2-3 grey levels, blur
0.8-1 px); every way a frame can fail (no marker, occluded, too small, cut off, no reference)
must say so and give no position.
"""

import numpy as np
import pytest

from regrasp_mjx.deploy import synthetic as S
from regrasp_mjx.deploy.marker import Estimate, MarkerEstimator

CAM = S.realsense_like_camera()
NOISY = S.Imaging(noise_sigma=2.5, blur_sigma_px=0.9)


def estimator(scene: S.HandScene, **kw) -> MarkerEstimator:
  kw.setdefault("palm_from_camera", scene.T_palm_cam())
  return MarkerEstimator(
    CAM,
    scene.marker_size_mm,
    scene.marker_id,
    scene.marker_kind,
    marker_offset_mm=scene.marker_offset_mm,
    **kw,
  )


def random_scene(rng, **kw) -> S.HandScene:
  return S.HandScene(
    distance_mm=rng.uniform(250, 600),
    tilt_deg=rng.uniform(0, 45),
    azimuth_deg=rng.uniform(-180, 180),
    roll_deg=rng.uniform(-30, 30),
    **kw,
  )


def assert_not_detected(e: Estimate, reason: str | None = None):
  assert not e.detected
  assert e.position_mm is None
  assert e.reason
  if reason is not None:
    assert reason in e.reason, e.reason


def test_accuracy_over_the_working_range():
  rng = np.random.default_rng(2024)
  errors, missed, n = [], 0, 0
  while n < 120:
    scene = random_scene(rng)
    y = rng.uniform(-60, 60)
    imaging = S.Imaging(
      noise_sigma=rng.uniform(2, 3),
      blur_sigma_px=rng.uniform(0.8, 1.0),
      gradient=(rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)),
      supersample=2,
    )
    frame, truth = S.render_hand(CAM, scene, y, imaging, rng)
    if not truth["marker_in_view"]:
      continue
    n += 1
    e = estimator(scene).estimate(frame)
    if not e.detected:
      missed += 1
      continue
    errors.append(e.position_mm - y)
    assert e.reprojection_error_px < 0.5
  err = np.abs(errors)
  assert 1 - missed / n >= 0.99, f"detected {n - missed} of {n}"
  assert err.mean() < 1.0 and np.percentile(err, 95) < 3.0, (err.mean(), np.percentile(err, 95))
  # Far inside the acceptance bounds; a regression to cornerSubPix-level bias would show here.
  assert err.mean() < 0.2


def test_pose_matches_truth():
  scene = S.HandScene(distance_mm=350, tilt_deg=25, azimuth_deg=40)
  frame, truth = S.render_hand(CAM, scene, 12.0, NOISY)
  e = estimator(scene).estimate(frame)
  assert e.detected and e.reason == ""
  np.testing.assert_allclose(e.T_cam_marker[:3, 3], truth["T_cam_marker"][:3, 3], atol=0.5)
  np.testing.assert_allclose(e.T_cam_marker[:3, :3], truth["T_cam_marker"][:3, :3], atol=0.02)
  np.testing.assert_allclose(e.T_palm_marker, truth["T_palm_marker"], atol=0.5)
  np.testing.assert_allclose(e.corners_px, truth["marker_corners_px"], atol=0.2)


def test_no_marker():
  scene = S.HandScene(distance_mm=400)
  frame, _ = S.render_hand(CAM, scene, 0.0, NOISY)
  # Another id is not the object's marker.
  other = MarkerEstimator(CAM, 50, 11, palm_from_camera=scene.T_palm_cam())
  assert_not_detected(other.estimate(frame), "no marker")
  # An empty scene (palm only).
  palm = S.render(CAM, scene.plates(0.0)[0][:1], NOISY)
  assert_not_detected(estimator(scene).estimate(palm), "no marker")
  # A flat grey frame and a frame of noise.
  assert_not_detected(estimator(scene).estimate(np.full((480, 640), 128, np.uint8)), "no marker")
  noise = np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8)
  assert_not_detected(estimator(scene).estimate(noise), "no marker")


@pytest.mark.parametrize("cover", ["corner", "half", "top border"])
def test_occluded_marker(cover):
  scene = S.HandScene(distance_mm=350, tilt_deg=20)
  y = 0.0
  # A grey finger-like plate 1 mm above the marker, placed in the marker's frame (x right,
  # y up); "top border" hides the whole top border module (8.3 mm) and a bit of the margin.
  s = scene.marker_size_mm / 2
  centre, size = {
    "corner": ((s, s), (30.0, 30.0)),
    "half": ((s, 0.0), (50.0, 80.0)),
    "top border": ((0.0, s - 3.0), (80.0, 12.0)),
  }[cover]
  T_cam_marker = np.linalg.inv(scene.T_palm_cam()) @ scene.T_palm_marker(y)
  finger = S.Plate(T_cam_marker @ S.make_T(None, (*centre, 1.0)), *size, reflectance=0.45)
  frame, truth = S.render_hand(CAM, scene, y, NOISY, extra_plates=[finger])
  assert truth["marker_in_view"]
  assert_not_detected(estimator(scene).estimate(frame))
  # The control: the same view without the occluder is detected.
  clear, _ = S.render_hand(CAM, scene, y, NOISY)
  assert estimator(scene).estimate(clear).detected


def test_marker_too_small():
  scene = S.HandScene(distance_mm=600, tilt_deg=10, marker_size_mm=12.0, plate_mm=(20.0, 20.0))
  frame, truth = S.render_hand(CAM, scene, 0.0, S.Imaging(noise_sigma=1.0, blur_sigma_px=0.5))
  assert truth["marker_in_view"] and truth["marker_side_px"] < 15
  e = estimator(scene, min_side_px=15).estimate(frame)
  assert_not_detected(e, "marker too small")
  # The control: with the size check relaxed the same frame is detected, so the check did it.
  assert estimator(scene, min_side_px=5).estimate(frame).detected


def test_marker_cut_off_by_the_image_border():
  # Aim the camera so the marker runs off the left edge (by 0-1, ~7 and ~40 px).
  for look_x in (116.5, 120.0, 135.0):
    scene = S.HandScene(distance_mm=300, tilt_deg=0, look_at_mm=(look_x, 55.0, 0.0))
    frame, truth = S.render_hand(CAM, scene, 0.0, NOISY)
    assert not truth["marker_in_view"]
    assert_not_detected(estimator(scene).estimate(frame))


def test_border_check_rejects_corners_near_the_edge():
  # Fully visible, its left corners 12 px from the edge.
  scene = S.HandScene(distance_mm=300, tilt_deg=0, look_at_mm=(110.0, 55.0, 0.0))
  frame, truth = S.render_hand(CAM, scene, 0.0, NOISY)
  assert truth["marker_in_view"] and 10 < truth["marker_corners_px"][:, 0].min() < 14
  assert estimator(scene).estimate(frame).detected
  assert_not_detected(estimator(scene, border_px=20).estimate(frame), "image border")


def test_qr_code():
  scene = S.HandScene(distance_mm=350, tilt_deg=25, azimuth_deg=30, marker_kind="qr")
  y = -20.0
  frame, _ = S.render_hand(CAM, scene, y, NOISY)
  e = estimator(scene).estimate(frame)
  assert e.detected and abs(e.position_mm - y) < 1.0
  assert estimator(scene, payload=scene.marker_payload).estimate(frame).detected
  assert_not_detected(estimator(scene, payload="another-object").estimate(frame), "QR payload")


def test_reference_marker():
  scene = S.HandScene(distance_mm=450, tilt_deg=30, reference_marker_id=3)
  kw = dict(
    palm_from_camera=None,
    reference_marker_id=3,
    reference_size_mm=scene.reference_size_mm,
    reference_T_palm_marker=np.array(scene.reference_T_palm_marker),
  )
  for y in (-40.0, 0.0, 35.0):
    frame, truth = S.render_hand(CAM, scene, y, NOISY)
    assert truth["reference_in_view"]
    e = estimator(scene, **kw).estimate(frame)
    assert e.detected and abs(e.position_mm - y) < 1.0, e
  # Without the reference marker in the scene: detected object, but no palm frame.
  bare = S.HandScene(distance_mm=450, tilt_deg=30)
  frame, _ = S.render_hand(CAM, bare, 0.0, NOISY)
  assert_not_detected(estimator(bare, **kw).estimate(frame), "reference marker missing")


def test_tracking_follows_a_slide_and_recovers():
  scene = S.HandScene(distance_mm=500, tilt_deg=30, azimuth_deg=15)
  rng = np.random.default_rng(5)
  tracked, full = estimator(scene, track=True), estimator(scene, track=False)
  ys = np.linspace(-50, 50, 12)
  frames = [S.render_hand(CAM, scene, y, NOISY, rng)[0] for y in ys]
  blank = np.full_like(frames[0], 60)
  for i, (y, frame) in enumerate(zip(ys, frames, strict=True)):
    if i == 6:
      assert_not_detected(tracked.estimate(blank), "no marker")
    a, b = tracked.estimate(frame), full.estimate(frame)
    assert a.detected and b.detected
    assert abs(a.position_mm - y) < 1.0
    # The window changes where the detector looks, not what the refinement measures.
    assert abs(a.position_mm - b.position_mm) < 0.05


def test_bgr_frames_and_bad_input():
  scene = S.HandScene(distance_mm=400)
  gray, _ = S.render_hand(CAM, scene, 0.0, NOISY)
  bgr, _ = S.render_hand(CAM, scene, 0.0, S.Imaging(noise_sigma=2.5, blur_sigma_px=0.9, bgr=True))
  a, b = estimator(scene).estimate(gray), estimator(scene).estimate(bgr)
  assert a.detected and b.detected and abs(a.position_mm - b.position_mm) < 1e-9
  with pytest.raises(ValueError, match="calibration is for 640x480"):
    estimator(scene).estimate(np.zeros((240, 320), np.uint8))
  with pytest.raises(ValueError, match="uint8"):
    estimator(scene).estimate(np.zeros((480, 640), np.float32))
  with pytest.raises(ValueError, match="exactly one way into the palm frame"):
    MarkerEstimator(CAM, 50, 0)
  with pytest.raises(ValueError, match="exactly one way into the palm frame"):
    MarkerEstimator(CAM, 50, 0, palm_from_camera=np.eye(4), reference_marker_id=1)
  with pytest.raises(ValueError, match="kind must be"):
    MarkerEstimator(CAM, 50, 0, "apriltag", palm_from_camera=np.eye(4))
  with pytest.raises(ValueError, match="4x4"):
    MarkerEstimator(CAM, 50, 0, palm_from_camera=np.eye(3))
  with pytest.raises(ValueError, match="not orthonormal"):
    MarkerEstimator(CAM, 50, 0, palm_from_camera=np.diag([2.0, 1, 1, 1]))


def test_synthetic_camera_is_deterministic_and_geometrically_exact():
  scene = S.HandScene(distance_mm=400, tilt_deg=35, azimuth_deg=-50)
  imaging = S.Imaging(noise_sigma=2.5, motion_blur_px=3.0, motion_blur_angle_deg=30)
  a, _ = S.render_hand(CAM, scene, 5.0, imaging, np.random.default_rng(3))
  b, _ = S.render_hand(CAM, scene, 5.0, imaging, np.random.default_rng(3))
  c, _ = S.render_hand(CAM, scene, 5.0, imaging, np.random.default_rng(4))
  np.testing.assert_array_equal(a, b)
  assert np.any(a != c)
  # Without noise, the marker's edges in the (distorted) frame sit where the camera model
  # projects them: the renderer and the estimator agree to a few hundredths of a pixel.
  clean = S.Imaging(noise_sigma=0.0, blur_sigma_px=0.9)
  for y in (-40.0, 0.0, 37.0):
    frame, truth = S.render_hand(CAM, scene, y, clean)
    e = estimator(scene).estimate(frame)
    err = np.linalg.norm(e.corners_px - truth["marker_corners_px"], axis=1)
    assert err.max() < 0.05, err


def test_an_exposure_is_the_mean_of_its_instants_and_smears_only_what_moves():
  # The sensor integrates light: an exposure over 9 instants of an 8 mm slide (11 px on this
  # camera) is their reflectance's mean, so it equals the mean of the 9 instantaneous frames up
  # to their quantization (each within 0.5 grey levels), and where nothing moved it is the same.
  scene, clean = S.HandScene(), S.Imaging(noise_sigma=0.0, blur_sigma_px=0.9)
  ys = np.linspace(6.0, 14.0, 9)
  instants = np.stack([S.render_hand(CAM, scene, y, clean)[0] for y in ys]).astype(float)
  frame = S.render_exposure(CAM, [scene.plates(y)[0] for y in ys], clean).astype(float)
  assert np.abs(frame - instants.mean(axis=0)).max() <= 1.0
  still = (instants == instants[0]).all(axis=0)
  assert 0.3 < still.mean() < 0.99
  assert np.abs(frame[still] - instants[0][still]).max() <= 1.0
  # What moved is smeared: far from the middle instant's frame where the object's edges passed.
  assert np.abs(frame - instants[4])[~still].mean() > 5.0
  # Exactly the mean of the instants' reflectance, although only the moving plates' window is
  # re-rendered after the first instant (with supersampling too).
  for imaging in (clean, S.Imaging(noise_sigma=0.0, blur_sigma_px=0.9, supersample=3)):
    sets = [scene.plates(y)[0] for y in ys]
    mean = np.mean([S._reflectance(CAM, p, imaging) for p in sets], axis=0)
    reference = S.finish(mean, imaging, np.random.default_rng(0))
    assert np.array_equal(S.render_exposure(CAM, sets, imaging), reference)
  assert S.render_exposure(CAM, [scene.plates(10.0)[0]], clean).tobytes() == (
    S.render_hand(CAM, scene, 10.0, clean)[0].tobytes()
  )
  with pytest.raises(ValueError, match="at least one scene"):
    S.render_exposure(CAM, [], clean)


def test_a_rolling_shutter_weighs_each_row_by_its_opening():
  # Instants 0, 1, 2, 3 (h = 1). A row open at 0.5 for 0 s is half instant 0, half 1; open from
  # 0 to 2 it averages the linear interpolation: (1/4, 1/2, 1/4, 0); from 1 to 3, (0, 1/4, 1/2,
  # 1/4); from 0.5 to 1.5 the hats of 0 and 2 each cover an eighth: (1/8, 3/4, 1/8, 0).
  t = np.arange(4.0)
  np.testing.assert_allclose(
    S.shutter_weights(t, np.array([0.5, 3.0]), 0.0), [[0.5, 0.5, 0, 0], [0, 0, 0, 1]]
  )
  w = S.shutter_weights(t, np.array([0.0, 1.0, 0.5]), 2.0)
  np.testing.assert_allclose(w[:2], [[0.25, 0.5, 0.25, 0], [0, 0.25, 0.5, 0.25]])
  np.testing.assert_allclose(S.shutter_weights(t, np.array([0.5]), 1.0), [[0.125, 0.75, 0.125, 0]])
  # A still scene is the instantaneous frame whatever the weights; equal weights in every row
  # are the global shutter's mean (to the quantization); with a slide, the rows that took the
  # last instant show the object where the last instant's frame does.
  scene, clean = S.HandScene(), S.Imaging(noise_sigma=0.0, blur_sigma_px=0.9)
  h, n = CAM.image_size[1], 5
  rng = np.random.default_rng(0)
  w = rng.dirichlet(np.ones(n), size=h)
  still = [scene.plates(10.0)[0]] * n
  assert S.render_exposure(CAM, still, clean, row_weights=w).tobytes() == (
    S.render_hand(CAM, scene, 10.0, clean)[0].tobytes()
  )
  sets = [scene.plates(y)[0] for y in np.linspace(6.0, 14.0, n)]
  mean = S.render_exposure(CAM, sets, clean).astype(int)
  even = S.render_exposure(CAM, sets, clean, row_weights=np.full((h, n), 1 / n)).astype(int)
  assert np.abs(mean - even).max() <= 1
  last = np.zeros((h, n))
  last[:, -1] = 1.0
  frame = S.render_exposure(CAM, sets, clean, row_weights=last).astype(int)
  assert np.abs(frame - S.render_hand(CAM, scene, 14.0, clean)[0].astype(int)).max() <= 1
  with pytest.raises(ValueError, match=r"row_weights must have shape \(480, 5\)"):
    S.render_exposure(CAM, sets, clean, row_weights=w[:, :4])


@pytest.mark.parametrize("travel_mm, detected", [(4.0, True), (16.0, False)])
def test_motion_blur_reads_the_exposure_middle_until_it_hides_the_code(travel_mm, detected):
  # Measured (bench/experiments/motion_blur.py, 200 frames per cell, this camera at 1.39 px per
  # mm): detected in every frame up to 5.6 px of smear with the error unchanged (mean 0.07 mm),
  # 0.99 at 8.3 px, none from 11.1 px on (a smear of more than one of the pattern's cells).
  scene, rng = S.HandScene(), np.random.default_rng(5)
  est = estimator(scene)
  for y in (-30.0, 0.0, 25.0):
    ys = y + travel_mm * (np.arange(16) + 0.5) / 16 - travel_mm / 2
    e = est.estimate(S.render_exposure(CAM, [scene.plates(v)[0] for v in ys], NOISY, rng))
    if detected:
      assert e.detected and abs(e.position_mm - y) < 0.4, (y, e)
    else:
      assert_not_detected(e)
