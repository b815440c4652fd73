"""Videos of evaluated trials: a recorded qpos trajectory replayed in MuJoCo's offscreen renderer.

The sweep keeps the full ``qpos`` of the trials chosen for video; each frame sets it in an
``MjData`` of the same asset, runs ``mj_forward`` and renders the ``side`` camera. A red sphere
in front of the rail marks the goal G_p (it tilts with the palm), and a caption gives the policy,
the cell and the time. MP4 through OpenCV's ``mp4v`` writer, or GIF through Pillow (by suffix,
or when OpenCV cannot open an MP4 writer).

MuJoCo reads ``MUJOCO_GL`` once, when it is first imported: a caller that wants a headless
backend sets it before anything imports mujoco (``eval.py --video`` does, and checks the
backend in a subprocess first, since a missing library fails only at the first context).
"""

from __future__ import annotations

import os
import pathlib
import shutil
import tempfile
from collections.abc import Sequence

import mujoco
import numpy as np

from regrasp_mjx import assets, io, mdp

GOAL_RGBA = np.array([0.9, 0.1, 0.1, 0.8], np.float32)
# In front of the rail (towards the side camera at +x): wider than every object's half-width.
GOAL_OFFSET_M = np.array([0.035, 0.0, 0.0])


def gl_backend() -> str:
  """The OpenGL backend MuJoCo uses (MUJOCO_GL, or its default: GLFW)."""
  return os.environ.get("MUJOCO_GL", "") or "glfw (default)"


def _goal_marker(scene: mujoco.MjvScene, pos: np.ndarray) -> None:
  if scene.ngeom >= scene.maxgeom:
    return
  mujoco.mjv_initGeom(
    scene.geoms[scene.ngeom],
    mujoco.mjtGeom.mjGEOM_SPHERE,
    np.array([0.005, 0.0, 0.0]),
    pos,
    np.eye(3).reshape(-1),
    GOAL_RGBA,
  )
  scene.ngeom += 1


def _caption(frame: np.ndarray, lines: Sequence[str]) -> np.ndarray:
  import cv2

  frame = np.ascontiguousarray(frame)
  for i, text in enumerate(lines):
    cv2.putText(
      frame, text, (10, 24 + 22 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA
    )
  return frame


def render_frames(
  object_name: str,
  qpos: np.ndarray,
  goal_mm: float | None = None,
  caption: str = "",
  ctrl_dt: float = 0.02,
  height: int = 480,
  width: int = 640,
  camera: str = "side",
) -> list[np.ndarray]:
  """RGB frames [height, width, 3] uint8 of a qpos trajectory [T, nq] of ``object_name``."""
  m = assets.load_model(object_name)
  qpos = np.asarray(qpos, np.float64)
  if qpos.ndim != 2 or qpos.shape[1] != m.nq:
    raise ValueError(f"qpos has shape {qpos.shape}, expected [T, {m.nq}] for {object_name}")
  ids = mdp.model_ids(m)
  d, scratch = mujoco.MjData(m), mujoco.MjData(m)
  renderer = mujoco.Renderer(m, height, width)
  frames = []
  try:
    for t, q in enumerate(qpos):
      d.qpos[:] = q
      mujoco.mj_forward(m, d)
      renderer.update_scene(d, camera=camera)
      if goal_mm is not None:
        scratch.qpos[:] = q
        scratch.qpos[ids.object_y_qpos] = goal_mm / 1000.0
        mujoco.mj_kinematics(m, scratch)
        _goal_marker(renderer.scene, scratch.xpos[ids.object_body] + GOAL_OFFSET_M)
      lines = [caption] if caption else []
      lines.append(
        f"t {t * ctrl_dt:.2f} s  O_p {q[ids.object_y_qpos] * 1000:+.1f} mm"
        + (f"  G_p {goal_mm:+.1f} mm" if goal_mm is not None else "")
      )
      frames.append(_caption(renderer.render(), lines))
  finally:
    renderer.close()
  return frames


def write_video(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float) -> pathlib.Path:
  """Writes RGB frames as MP4 (``mp4v``) or, for a ``.gif`` path or without an MP4 writer, GIF.

  Atomically, as ``io.atomic_write_bytes`` writes, so an interrupted ``eval.py --video`` leaves
  no truncated video under the final name: the file is encoded under its final name (whose
  suffix picks OpenCV's container) inside a hidden temporary folder beside ``path``, fsynced and
  renamed into place. A failure removes the folder; one a killed process leaves behind is named
  as ``io.is_temporary`` recognises (``.NAME.*.tmp``).
  """
  path = pathlib.Path(path)
  if not frames:
    raise ValueError(f"{path}: no frames to write")
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp_dir = pathlib.Path(
    tempfile.mkdtemp(prefix=f".{path.name}.", suffix=io.TMP_SUFFIX, dir=path.parent)
  )
  try:
    written = _write_frames(frames, tmp_dir / path.name, fps)
    final = path.with_suffix(written.suffix)  # .gif where no MP4 writer opened
    with open(written, "rb") as f:
      os.fsync(f.fileno())
    os.replace(written, final)
  finally:
    shutil.rmtree(tmp_dir, ignore_errors=True)
  io.fsync_dir(final.parent)
  return final


def _write_frames(frames: Sequence[np.ndarray], path: pathlib.Path, fps: float) -> pathlib.Path:
  """``write_video``'s encoding, straight to ``path`` (or its ``.gif`` sibling); returns it."""
  if path.suffix.lower() != ".gif":
    import cv2

    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if writer.isOpened():
      try:
        for f in frames:
          writer.write(np.ascontiguousarray(f[..., ::-1]))
      finally:
        writer.release()
      # OpenCV's write reports nothing (a full disk included): count what the file holds.
      cap = cv2.VideoCapture(str(path))
      got = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
      cap.release()
      if got != len(frames):
        raise OSError(f"{path.name}: the video holds {got} of its {len(frames)} frames")
      return path
    path = path.with_suffix(".gif")
  from PIL import Image

  images = [Image.fromarray(f) for f in frames]
  images[0].save(
    path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0
  )
  return path


def render_trial(
  object_name: str,
  qpos: np.ndarray,
  path: str | os.PathLike,
  goal_mm: float | None = None,
  caption: str = "",
  ctrl_dt: float = 0.02,
  height: int = 480,
  width: int = 640,
) -> pathlib.Path:
  """Renders a qpos trajectory [T, nq] to a video at the control rate; returns the file."""
  frames = render_frames(object_name, qpos, goal_mm, caption, ctrl_dt, height, width)
  return write_video(frames, path, fps=1.0 / ctrl_dt)
