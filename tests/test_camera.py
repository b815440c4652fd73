"""Frame sources: an image folder and a video file read back; bad specs refused clearly."""

import importlib.util
import time

import cv2
import numpy as np
import pytest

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


def _read_all(src: ThreadedSource, timeout_s: float = 30.0) -> tuple[int, float]:
  """(frames seen, seconds) until the reader thread has exhausted its source."""
  t0 = time.monotonic()
  seen = 0
  while not src.exhausted and time.monotonic() - t0 < timeout_s:
    seen += src.poll() is not None
    time.sleep(0.002)
  return seen + (src.poll() is not None), time.monotonic() - t0


class _LiveFolder(ImageFolderSource):
  live = True  # stands for a camera: delivers at its own rate, so it is never paced


def test_recordings_are_paced_at_fps_live_cameras_not(tmp_path):
  # A live camera read slower than it delivers hands out its driver's queued, stale frames.
  for i, img in enumerate(frames(6)):
    cv2.imwrite(str(tmp_path / f"{i}.png"), img)
  paced = ThreadedSource(open_source(tmp_path), fps=20.0)
  seen, took = _read_all(paced)
  paced.close()
  assert paced.error is None and seen >= 1
  assert took >= 5 / 20.0  # six frames, five intervals of 1/20 s at least
  live = ThreadedSource(_LiveFolder(tmp_path), fps=1.0)  # paced, it would take 5 s
  seen, took = _read_all(live)
  live.close()
  assert live.error is None and took < 3.0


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
