"""Frame sources: an image folder and a video file read back; bad specs refused clearly."""

import importlib.util
import re
import threading
import time

import cv2
import numpy as np
import pytest

from regrasp_mjx.deploy import run as run_lib
from regrasp_mjx.deploy.camera import ImageFolderSource, SourceError, open_source
from regrasp_mjx.deploy.run import ThreadedSource


def frames(n=5, h=48, w=64):
  # Smooth content, so JPEG (MJPG) round trips stay close.
  yy, xx = np.mgrid[0:h, 0:w]
  return [((xx * 3 + yy * 2 + 20 * i) % 256).astype(np.uint8) for i in range(n)]


def test_image_folder_in_sorted_order(tmp_path):
  imgs = frames(4)
  for i, name in zip([2, 0, 3, 1], ["c.png", "a.png", "d.png", "b.png"], strict=True):
    cv2.imwrite(str(tmp_path / name), imgs[i])
  (tmp_path / "notes.txt").write_text("ignored")
  with open_source(tmp_path, fps=10.0) as src:
    assert isinstance(src, ImageFolderSource)
    got = list(src)
    assert src.read()[0] is None  # stays exhausted
  order = [0, 1, 2, 3]  # a, b, c, d
  assert len(got) == 4
  for (frame, _), i in zip(got, order, strict=True):
    np.testing.assert_array_equal(frame, imgs[i])
  assert [t for _, t in got] == pytest.approx([0.0, 0.1, 0.2, 0.3])
  with pytest.raises(SourceError, match="read after close"):
    src.read()


class _LiveFolder(ImageFolderSource):
  """Stands for a live camera: its frames at its own rate, never paced; a grab fails (None, as
  cv2's read gives) at the read numbers in ``failing`` and after the folder's last frame."""

  live = True

  def __init__(self, folder, failing=()):
    super().__init__(folder)
    self.failing, self.reads, self.delivered = set(failing), 0, 0

  def read(self):
    self.reads += 1
    if self.reads in self.failing:
      return None, time.monotonic()
    frame, t = super().read()
    self.delivered += frame is not None
    return frame, t


def _wait(done, timeout_s: float = 30.0) -> float:
  """Seconds until ``done()``."""
  t0 = time.monotonic()
  while not done() and time.monotonic() - t0 < timeout_s:
    time.sleep(0.002)
  return time.monotonic() - t0


def test_recordings_are_paced_at_fps_live_cameras_not(tmp_path):
  # A live camera read slower than it delivers hands out its driver's queued, stale frames.
  for i, img in enumerate(frames(6)):
    cv2.imwrite(str(tmp_path / f"{i}.png"), img)
  paced = ThreadedSource(open_source(tmp_path), fps=20.0)
  took = _wait(lambda: paced.exhausted)
  paced.close()
  assert paced.error is None
  assert took >= 5 / 20.0  # six frames, five intervals of 1/20 s at least
  live = ThreadedSource(_LiveFolder(tmp_path), fps=1.0)  # paced, it would take 5 s
  took = _wait(lambda: live.source.delivered == 6)
  live.close()
  assert live.error is None and took < 3.0


def test_a_live_camera_survives_failed_grabs_and_reports_a_dead_one(tmp_path, monkeypatch):
  # One failed grab had ended the camera's reader for the rest of the run, with nothing said.
  for i, img in enumerate(frames(6)):
    cv2.imwrite(str(tmp_path / f"{i}.png"), img)
  flaky = ThreadedSource(_LiveFolder(tmp_path, failing={3, 5}))
  _wait(lambda: flaky.source.delivered == 6)
  assert flaky.error is None and not flaky.exhausted and flaky.failed_reads >= 2
  flaky.close()
  # A camera that gives nothing stops the reader after LIVE_GIVE_UP_S, naming the camera.
  monkeypatch.setattr(run_lib, "LIVE_GIVE_UP_S", 0.2)
  dead = ThreadedSource(_LiveFolder(tmp_path, failing=range(1, 10**6)))
  took = _wait(lambda: dead.exhausted)
  dead.close()
  assert dead.failed_reads > 1 and 0.2 <= took < 10.0
  assert f"{tmp_path}: no frame for 0.2 s (" in str(dead.error), dead.error


class _HungCamera(_LiveFolder):
  """A live camera whose second grab hangs until ``release`` is set; records close()'s thread."""

  def __init__(self, folder):
    super().__init__(folder)
    self.release, self.closed_by = threading.Event(), None

  def read(self):
    if self.reads >= 1:
      self.release.wait(30.0)
    return super().read()

  def close(self):
    self.closed_by = threading.current_thread().name
    super().close()


def test_close_leaves_a_hung_cameras_release_to_its_reader(tmp_path, monkeypatch):
  # close() had released the device under the read still in progress on the camera thread.
  cv2.imwrite(str(tmp_path / "0.png"), frames(1)[0])
  monkeypatch.setattr(run_lib, "CLOSE_WAIT_S", 0.1)
  hung = _HungCamera(tmp_path)
  src = ThreadedSource(hung)
  _wait(lambda: hung.reads >= 1 and src.poll() is not None)
  src.close()
  assert hung.closed_by is None  # still inside read
  hung.release.set()
  assert _wait(lambda: hung.closed_by is not None, 10.0) < 10.0
  assert hung.closed_by == "camera"  # the reading thread, once its read returned
  # A camera whose reader is not stuck is closed by close() itself.
  quick = _LiveFolder(tmp_path)
  ThreadedSource(quick).close()
  assert quick._closed


def test_video_file_round_trip(tmp_path):
  path = tmp_path / "clip.avi"
  imgs = frames(6)
  writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (64, 48))
  assert writer.isOpened()
  for f in imgs:
    writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
  writer.release()
  with open_source(str(path)) as src:
    got = list(src)
  assert len(got) == len(imgs)
  for (frame, _), ref in zip(got, imgs, strict=True):
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert np.abs(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(int) - ref).mean() < 6
  ts = [t for _, t in got]
  assert all(b > a for a, b in zip(ts, ts[1:], strict=False))
  # Opened for the calibration's size: the same file passes, another size is refused at open.
  with open_source(str(path), size=(64, 48)) as src:
    assert src.read()[0].shape == (48, 64, 3)
  want = f"video {path}: 64x48 frames, but the calibration is for 640x480 (calibrate at this"
  with pytest.raises(SourceError, match=re.escape(want)):
    open_source(str(path), size=(640, 480))


def test_image_folder_is_checked_against_the_calibrations_size(tmp_path):
  # The estimator takes frames of its calibration's size only; a folder of other frames had
  # been refused frame by frame, each a missed position.
  for i, img in enumerate(frames(3)):
    cv2.imwrite(str(tmp_path / f"{i}.png"), img)
  with open_source(tmp_path, size=(64, 48)) as src:
    assert len(list(src)) == 3  # the check reads no frame away
  with pytest.raises(
    SourceError, match=r"\(0.png\): 64x48 frames, but the calibration is for 48x64"
  ):
    open_source(tmp_path, size=(48, 64))


@pytest.mark.parametrize(
  "spec, msg",
  [
    ("/no/such/place", "no such file or directory"),
    ("", "empty"),
    (-1, "must be >= 0"),
    (2.5, "expected a path, a camera index or 'realsense'"),
    ("realsense:", "give a serial"),
  ],
)
def test_bad_specs(spec, msg):
  with pytest.raises(SourceError, match=msg):
    open_source(spec)


def test_unopenable_sources(tmp_path):
  with pytest.raises(SourceError, match="no images"):
    open_source(tmp_path)
  junk = tmp_path / "clip.avi"
  junk.write_text("not a video")
  with pytest.raises(SourceError, match="could not be opened"):
    open_source(junk)
  with pytest.raises(SourceError, match="camera 97: could not be opened"):
    open_source(97)
  bad = tmp_path / "imgs"
  bad.mkdir()
  (bad / "a.png").write_text("broken")
  with open_source(bad) as src, pytest.raises(SourceError, match="a.png: unreadable"):
    src.read()


@pytest.mark.skipif(
  importlib.util.find_spec("pyrealsense2") is not None, reason="pyrealsense2 is installed"
)
def test_realsense_without_pyrealsense2_fails_at_open():
  # The module imported fine (this file imports it); the error comes at open time.
  for spec in ("realsense", "realsense:123456"):
    with pytest.raises(SourceError, match="pyrealsense2 is not installed"):
      open_source(spec)
