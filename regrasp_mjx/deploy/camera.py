"""Frame sources behind one interface: image folders, video files, OpenCV cameras, RealSense.

``open_source(spec)`` picks the source from a string (or an int):

- ``"realsense"`` or ``"realsense:SERIAL"``: an Intel RealSense colour stream through
  ``pyrealsense2``, imported only here, so the package imports without it and a missing
  ``pyrealsense2`` is reported when such a source is opened;
- an integer, or a string of digits: an OpenCV camera index (``cv2.VideoCapture(i)``);
- a directory: its image files in sorted name order;
- a file: a video read with ``cv2.VideoCapture``.

Every source returns ``(frame, timestamp_s)`` from ``read()``, with ``frame`` a BGR (or, for
greyscale images, HxW) ``uint8`` array and ``None`` once the source is exhausted. With
``size=(width, height)`` (the calibration's image size: the marker estimator takes frames of that
size only) a source checks its frames' size when it opens: a RealSense stream and an OpenCV
camera are asked for that size, a video file and an image folder (its first image) are checked,
and a mismatch raises SourceError then, not on every frame. Timestamps
are seconds: the frame index over ``fps`` for folders, the container's position for videos,
and ``time.monotonic()`` at capture for live cameras (RealSense: its own clock, converted to s).
"""

from __future__ import annotations

import abc
import os
import pathlib
import time

import cv2
import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


class SourceError(ValueError):
  """A frame source cannot be opened or read; the message names it and says why."""


class FrameSource(abc.ABC):
  """A stream of frames. Use as a context manager, or call ``close()``."""

  name: str = "source"
  live: bool = False
  """A camera that delivers frames at its own rate (True), or a recording that is read as fast
  as it is asked (False: a folder, a video file)."""

  @abc.abstractmethod
  def read(self) -> tuple[np.ndarray | None, float]:
    """The next frame and its timestamp in seconds; ``(None, t)`` when there are no more."""

  @abc.abstractmethod
  def close(self) -> None:
    """Releases the device or file; reading afterwards is an error."""

  def __enter__(self) -> FrameSource:
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def __iter__(self):
    """Yields ``(frame, timestamp_s)`` until the source is exhausted."""
    while True:
      frame, t = self.read()
      if frame is None:
        return
      yield frame, t


class ImageFolderSource(FrameSource):
  """The image files of a directory, in sorted name order, at a nominal ``fps``."""

  def __init__(
    self, folder: str | os.PathLike, fps: float = 30.0, size: tuple[int, int] | None = None
  ):
    self.folder = pathlib.Path(folder)
    if not self.folder.is_dir():
      raise SourceError(f"image folder {self.folder}: not a directory")
    if not fps > 0:
      raise SourceError(f"image folder {self.folder}: fps must be > 0, got {fps}")
    self.files = sorted(f for f in self.folder.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    if not self.files:
      raise SourceError(f"image folder {self.folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    self.fps = float(fps)
    self.name = str(self.folder)
    self._i = 0
    self._closed = False
    if size is not None:
      first = _imread(self.files[0])
      _check_size(f"image folder {self.folder} ({self.files[0].name})", first.shape, size)

  def read(self) -> tuple[np.ndarray | None, float]:
    if self._closed:
      raise SourceError(f"image folder {self.folder}: read after close")
    t = self._i / self.fps
    if self._i >= len(self.files):
      return None, t
    f = self.files[self._i]
    frame = _imread(f)
    if frame.dtype != np.uint8:
      raise SourceError(f"image {f}: {frame.dtype} pixels, expected 8-bit")
    if frame.ndim == 3 and frame.shape[2] == 4:
      frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    self._i += 1
    return frame, t

  def close(self) -> None:
    self._closed = True


class VideoCaptureSource(FrameSource):
  """A video file or a camera index through ``cv2.VideoCapture``."""

  def __init__(self, target: str | int, *, live: bool, size: tuple[int, int] | None = None):
    self.live = live
    self.name = f"camera {target}" if live else f"video {target}"
    self._cap = cv2.VideoCapture(target)
    if not self._cap.isOpened():
      self._cap.release()
      what = "could not be opened (no such device, or in use)" if live else "could not be opened"
      raise SourceError(f"{self.name}: {what}")
    if size is not None:
      if live:  # a request; the driver picks its nearest mode, read back below
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
      got = (
        int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
      )
      if got == (0, 0) and live:  # a backend that knows its size only once it has grabbed
        ok, frame = self._cap.read()
        got = frame.shape[:2] if ok else got
      try:
        _check_size(self.name, got, size)
      except SourceError:
        self.close()
        raise

  def read(self) -> tuple[np.ndarray | None, float]:
    if self._cap is None:
      raise SourceError(f"{self.name}: read after close")
    ok, frame = self._cap.read()
    t = time.monotonic() if self.live else self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
    if not ok:
      return None, t
    return frame, t

  def close(self) -> None:
    if self._cap is not None:
      self._cap.release()
      self._cap = None


class RealSenseSource(FrameSource):
  """The colour stream of an Intel RealSense camera (the paper's D4xx) via ``pyrealsense2``."""

  live = True

  def __init__(
    self,
    serial: str | None = None,
    width: int = 640,
    height: int = 480,
    fps: int = 30,
    timeout_ms: int = 1000,
  ):
    try:
      import pyrealsense2 as rs  # only here: the package must import on machines without it
    except ImportError as e:
      raise SourceError(
        "realsense: pyrealsense2 is not installed (pip install pyrealsense2, "
        "or the project's 'realsense' extra)"
      ) from e
    self.name = f"realsense {serial or '(first device)'}"
    self._rs = rs
    self._timeout_ms = int(timeout_ms)
    self._pipe = rs.pipeline()
    cfg = rs.config()
    if serial:
      cfg.enable_device(serial)
    cfg.enable_stream(rs.stream.color, width, height, rs.format.bgr8, fps)
    try:
      self._pipe.start(cfg)
    except RuntimeError as e:
      raise SourceError(
        f"{self.name}: could not start a {width}x{height} colour stream at {fps} fps ({e})"
      ) from e

  def read(self) -> tuple[np.ndarray | None, float]:
    if self._pipe is None:
      raise SourceError(f"{self.name}: read after close")
    try:
      frames = self._pipe.wait_for_frames(self._timeout_ms)
    except RuntimeError as e:
      raise SourceError(f"{self.name}: no frame within {self._timeout_ms} ms ({e})") from e
    color = frames.get_color_frame()
    if not color:
      return None, time.monotonic()
    # get_timestamp() is in milliseconds on the device (or host) clock.
    return np.asanyarray(color.get_data()).copy(), color.get_timestamp() / 1000.0

  def close(self) -> None:
    if self._pipe is not None:
      try:
        self._pipe.stop()
      finally:
        self._pipe = None


def open_source(
  spec: str | int | os.PathLike, *, size: tuple[int, int] | None = None, **kwargs
) -> FrameSource:
  """Opens the frame source ``spec`` names (see the module docstring); raises SourceError.

  ``size`` is the frames' ``(width, height)`` every source is opened for and checked against
  (the module docstring). ``kwargs`` go to the source: ``fps`` for folders; ``fps``,
  ``timeout_ms`` for RealSense.
  """
  if isinstance(spec, bool):
    raise SourceError(f"frame source {spec!r}: expected a path, a camera index or 'realsense'")
  if isinstance(spec, int):
    if spec < 0:
      raise SourceError(f"camera index {spec}: must be >= 0")
    _no_options(f"camera {spec}", kwargs)
    return VideoCaptureSource(spec, live=True, size=size)
  if not isinstance(spec, str | os.PathLike):
    raise SourceError(f"frame source {spec!r}: expected a path, a camera index or 'realsense'")
  text = os.fspath(spec)
  if text.strip() == "":
    raise SourceError("frame source '': empty")
  if is_realsense(text):
    serial = text.partition(":")[2] or None
    if text.endswith(":"):
      raise SourceError(f"frame source {text!r}: give a serial after 'realsense:' or none")
    if size is not None:
      kwargs = {**kwargs, "width": size[0], "height": size[1]}
    return RealSenseSource(serial, **kwargs)
  if text.isdigit():
    _no_options(f"camera {text}", kwargs)
    return VideoCaptureSource(int(text), live=True, size=size)
  path = pathlib.Path(text)
  if path.is_dir():
    return ImageFolderSource(path, size=size, **kwargs)
  if path.is_file():
    _no_options(f"video {path}", kwargs)
    return VideoCaptureSource(str(path), live=False, size=size)
  raise SourceError(
    f"frame source {text!r}: no such file or directory (expected a folder of images, a video "
    "file, a camera index, 'realsense' or 'realsense:SERIAL')"
  )


def is_realsense(spec: str | int | os.PathLike) -> bool:
  """``spec`` names a RealSense camera (``realsense`` or ``realsense:SERIAL``)."""
  return isinstance(spec, str) and (spec == "realsense" or spec.startswith("realsense:"))


def _imread(path: pathlib.Path) -> np.ndarray:
  frame = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
  if frame is None:
    raise SourceError(f"image {path}: unreadable (not an image format OpenCV reads)")
  return frame


def _check_size(name: str, shape: tuple[int, ...], size: tuple[int, int]) -> None:
  """Raises SourceError unless frames of ``shape`` (H, W, ...) are ``size`` (W, H)."""
  h, w = shape[:2]
  if (w, h) != tuple(size):
    raise SourceError(
      f"{name}: {w}x{h} frames, but the calibration is for {size[0]}x{size[1]} "
      "(calibrate at this size, or set the camera to the calibration's)"
    )


def _no_options(name: str, kwargs: dict) -> None:
  if kwargs:
    raise SourceError(f"{name}: takes no options, got {', '.join(sorted(kwargs))}")
