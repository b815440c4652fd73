"""Calibration: intrinsics recovered from synthetic chessboard views; bad inputs refused clearly."""

import json
import os
import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pytest

from regrasp_mjx.deploy import synthetic as S
from regrasp_mjx.deploy.calibrate import (
  CalibrationError,
  CalibrationFileError,
  CameraCalibration,
  board_points,
  calibrate_images,
  main,
)

REPO = pathlib.Path(__file__).resolve().parent.parent
BOARD, SQUARE_MM = (9, 6), 25.0
TRUE = S.realsense_like_camera(dist=(-0.12, 0.08, 0.0008, -0.0005, 0.0))


@pytest.fixture(scope="module")
def board_images(tmp_path_factory):
  """13 views of a 9x6 board at 0.35-0.65 m, written as PNG files."""
  folder = tmp_path_factory.mktemp("views")
  rng = np.random.default_rng(7)
  imaging = S.Imaging(noise_sigma=2.0, blur_sigma_px=0.8, background=0.5, supersample=2)
  for i, T in enumerate(S.random_board_poses(TRUE, BOARD, SQUARE_MM, 13, rng)):
    img = S.render(TRUE, [S.chessboard_plate(T, BOARD, SQUARE_MM)], imaging, rng)
    cv2.imwrite(str(folder / f"view_{i:02d}.png"), img)
  return folder


def run_cli(*args, cwd=None):
  env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
  return subprocess.run(
    [sys.executable, "-m", "regrasp_mjx.deploy.calibrate", *map(str, args)],
    env=env,
    capture_output=True,
    text=True,
    timeout=120,
    cwd=cwd,
  )


def test_recovers_intrinsics(board_images):
  res = calibrate_images([board_images], BOARD, SQUARE_MM)
  c = res.calibration
  assert len(res.used) >= 12
  assert abs(c.fx / TRUE.fx - 1) < 0.01 and abs(c.fy / TRUE.fy - 1) < 0.01, c.K
  assert abs(c.K[0, 2] - TRUE.K[0, 2]) < 3 and abs(c.K[1, 2] - TRUE.K[1, 2]) < 3
  assert c.rms_px < 0.5
  assert c.image_size == (640, 480)
  np.testing.assert_allclose(c.dist[:2], TRUE.dist[:2], atol=0.03)
  assert max(res.per_view_rms_px) < 0.5


def test_cli_writes_a_loadable_file(board_images, tmp_path, capsys):
  out = tmp_path / "camera.json"
  assert main([str(board_images), "--board", "9x6", "--square-mm", "25", "--out", str(out)]) == 0
  text = capsys.readouterr().out
  assert "RMS reprojection error" in text and "fx=" in text
  c = CameraCalibration.load(out)
  assert abs(c.fx / TRUE.fx - 1) < 0.01
  assert json.loads(out.read_text())["format"] == "regrasp_mjx.camera"


def test_too_few_views(board_images, tmp_path, capsys):
  files = sorted(board_images.iterdir())[:3]
  with pytest.raises(CalibrationError, match=r"only 3 usable view\(s\).*need at least 5"):
    calibrate_images(files, BOARD, SQUARE_MM)
  assert main([*map(str, files), "--out", str(tmp_path / "c.json")]) == 2
  err = capsys.readouterr().err
  assert err.startswith("error: only 3 usable") and err.count("\n") == 1
  assert not (tmp_path / "c.json").exists()


def test_views_of_parallel_boards_are_refused(tmp_path, capsys):
  # Six views facing the camera (in-plane turns only): Zhang's method cannot separate the focal
  # length from the distance, and it wrote fx 12,434 px for 615 at an RMS of 0.025 px, exit 0.
  centre = board_points(BOARD, SQUARE_MM).mean(axis=0)
  for i in range(6):
    R = S.rot_z(3 * i)
    T = S.make_T(R, np.array([10 * (i % 3 - 1), 10 * (i % 2), 480 + 10 * i]) - R @ centre)
    cv2.imwrite(str(tmp_path / f"v{i}.png"), S.render(TRUE, [S.chessboard_plate(T, BOARD, 25)]))
  with pytest.raises(
    CalibrationError, match=r"differ by at most 1\.\d degrees between views, need 20"
  ):
    calibrate_images([tmp_path], BOARD, SQUARE_MM)
  assert main([str(tmp_path), "--out", str(tmp_path / "c.json")]) == 2
  assert "tilt it 20-45 degrees between views" in capsys.readouterr().err
  assert not (tmp_path / "c.json").exists()


def test_bad_image_sets(board_images, tmp_path):
  files = sorted(board_images.iterdir())
  small = tmp_path / "small.png"
  cv2.imwrite(str(small), np.full((240, 320), 128, np.uint8))
  with pytest.raises(CalibrationError, match="320x240 but .* is 640x480"):
    calibrate_images([*files[:6], small], BOARD, SQUARE_MM)
  blank = tmp_path / "blank"
  blank.mkdir()
  for i in range(2):
    cv2.imwrite(str(blank / f"{i}.png"), np.full((480, 640), 200, np.uint8))
  with pytest.raises(CalibrationError, match="no 9x6 chessboard .* found in any of 2 image"):
    calibrate_images([blank], BOARD, SQUARE_MM)
  with pytest.raises(CalibrationError, match="no 7x5 chessboard"):
    calibrate_images(files[:2], (7, 5), SQUARE_MM)  # the wrong --board
  junk = tmp_path / "junk.png"
  junk.write_text("not an image")
  with pytest.raises(CalibrationError, match="junk.png: unreadable image"):
    calibrate_images([junk], BOARD, SQUARE_MM)
  with pytest.raises(CalibrationError, match="missing.png: no such file"):
    calibrate_images([tmp_path / "missing.png"], BOARD, SQUARE_MM)
  with pytest.raises(CalibrationError, match="square size"):
    calibrate_images(files, BOARD, -1.0)


@pytest.mark.parametrize(
  "args, msg",
  [
    (["missing.png"], "error: missing.png: no such file"),
    (["x.png", "--board", "9by6"], "error: --board must look like 9x6"),
    (["x.png", "--square-mm", "abc"], "error: argument --square-mm: invalid float value"),
    ([], "error: the following arguments are required: images"),
    (["x.png", "--min-views", "0"], "error: min_views must be >= 3 (Zhang's method needs three"),
  ],
)
def test_cli_bad_input_exits_2_with_one_line(tmp_path, args, msg):
  r = run_cli(*args, cwd=tmp_path)
  assert r.returncode == 2
  assert r.stderr.startswith(msg), r.stderr
  assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def test_calibration_file_round_trip_and_errors(tmp_path):
  p = TRUE.save(tmp_path / "cam.json")
  c = CameraCalibration.load(p)
  np.testing.assert_array_equal(c.K, TRUE.K)
  np.testing.assert_array_equal(c.dist, TRUE.dist)
  assert c.image_size == TRUE.image_size
  good = json.loads(p.read_text())

  def write(obj, raw=None):
    f = tmp_path / f"bad{len(list(tmp_path.iterdir()))}.json"
    f.write_text(raw if raw is not None else json.dumps(obj))
    return f

  cases = [
    (write(None, raw="{not json"), "not valid JSON"),
    (write([1, 2]), "expected a JSON object"),
    (write({**good, "format": "other"}), "format is 'other'"),
    (write({**good, "format_version": 9}), "unknown format_version 9"),
    (write({k: v for k, v in good.items() if k != "K"}), "missing K"),
    (write({**good, "K": [[1, 0], [0, 1]]}), r"K must be 3x3, got shape \(2, 2\)"),
    (write({**good, "dist": [0.1, 0.2, 0.3]}), "dist must have one of"),
    (write(None, raw=json.dumps(good).replace("0.0008", "NaN")), "must be finite"),
    (write({**good, "image_size": [640]}), "image_size must be"),
    (write({**good, "K": [[600, 0, 320], [0, 600, 240], [0, 0, 0]]}), "not a camera matrix"),
    (tmp_path / "nope.json", "no such file"),
  ]
  for path, msg in cases:
    with pytest.raises(CalibrationFileError, match=msg) as e:
      CameraCalibration.load(path)
    assert str(path) in str(e.value)
