"""The marker estimate of a sliding object against the camera's exposure time (motion blur)
and its rolling shutter's readout time.

  python bench/experiments/motion_blur.py [--frames 100] [--speeds 0,100,200,400]
    [--exposures-ms 0,5,10,20,30] [--accel-mm-s2 700] [--readouts-ms 0,10,20,30]
    [--readout-speeds 100,200,300] [--readout-exposures-ms 0,10]
    [--out bench/results/motion_blur_cpu.json]

The simulated robot's camera and scene (``simrobot.Renderer``: the default hand scene, 0.9 px
optical blur, noise 2.5 grey levels), each frame exposed over the object's positions at
``simrobot.exposure_times`` (as the robot renders them), JPEG-encoded at the robot's quality
and decoded, then estimated as the controller does (``run.MarkerSetup.from_scene(...)
.estimator``). The truth is the position at the exposure's middle, the instant the robot
stamps. Four tables:

- constant speed: detection rate and error per speed x exposure, the same random positions
  (-50 to 50 mm) in every cell;
- constant acceleration from rest (the slide's start): the error of 20 frames whose middles
  are 0-190 ms after the start, per exposure;
- rendering cost on one thread: ``simrobot.Renderer.render`` of 1-16 instants over 4 mm, and
  the same frames rendered whole at every instant (the reference the windowed rendering of
  ``synthetic.render_exposure`` equals), 30 calls each, plus the physics' step taken one
  substep at a time (as an exposure's history needs) against ``nstep``;
- rolling shutter: per speed x readout x exposure, the error against the position at the
  frame's stamp (its middle row's time, what a controller without ``--readout-s`` uses) and at
  ``run.detection_time`` (the marker's row), the same random positions, and the rendering time
  of those frames (the robot renders ``simrobot.shutter_times``, weighed per row).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

import cv2
import mujoco
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

from regrasp_mjx import io  # noqa: E402
from regrasp_mjx.config import EnvConfig  # noqa: E402
from regrasp_mjx.deploy import run, simrobot  # noqa: E402
from regrasp_mjx.deploy import synthetic as S  # noqa: E402
from regrasp_mjx.sim import RegraspSim  # noqa: E402


def _estimate(renderer, estimator, ys, quality: int):
  ok, jpg = cv2.imencode(".jpg", renderer.render(list(ys)), [cv2.IMWRITE_JPEG_QUALITY, quality])
  return estimator.estimate(cv2.imdecode(jpg, cv2.IMREAD_GRAYSCALE))


def _ms_per_call(fn, n: int = 30) -> float:
  fn()
  t = time.perf_counter()
  for _ in range(n):
    fn()
  return (time.perf_counter() - t) / n * 1e3


def constant_speed(renderer, estimator, ys, speeds, exposures, px_per_mm, quality) -> list:
  rows = []
  for v in speeds:
    for e in exposures:
      errs = []
      for y in ys:
        # Positions at the robot's instants of an exposure ending at e, centred on y at e / 2.
        ts = simrobot.exposure_times(e, e, abs(v) * e)
        est = _estimate(renderer, estimator, y + v * (ts - e / 2), quality)
        if est.detected:
          errs.append(est.position_mm - float(y))
      a = np.abs(errs)
      r = {
        "speed_mm_s": v,
        "exposure_ms": e * 1000.0,
        "smear_px": v * e * px_per_mm,
        "detection_rate": len(errs) / len(ys),
        "mean_abs_mm": float(a.mean()) if errs else math.nan,
        "p95_abs_mm": float(np.percentile(a, 95)) if errs else math.nan,
        "bias_mm": float(np.mean(errs)) if errs else math.nan,
      }
      rows.append(r)
      print(
        f"{v:6.0f} mm/s {r['exposure_ms']:5.1f} ms  smear {r['smear_px']:5.1f} px  "
        f"detected {r['detection_rate']:.2f}  |err| mean {r['mean_abs_mm']:.2f} "
        f"p95 {r['p95_abs_mm']:.2f}  bias {r['bias_mm']:+.2f} mm",
        flush=True,
      )
  return rows


def constant_acceleration(renderer, estimator, accel, exposures, quality) -> list:
  def y(t):
    return -0.5 * accel * np.maximum(t, 0.0) ** 2

  rows = []
  for e in exposures:
    errs = []
    for mid in np.arange(20) * 0.01:
      t_end = mid + e / 2
      ts = simrobot.exposure_times(t_end, e, abs(y(t_end) - y(t_end - e)))
      est = _estimate(renderer, estimator, y(ts), quality)
      errs.append(est.position_mm - float(y(mid)) if est.detected else math.nan)
    a = np.abs(errs)
    rows.append(
      {
        "exposure_ms": e * 1000.0,
        "max_abs_mm": float(np.nanmax(a)),
        "missed": int(np.isnan(a).sum()),
      }
    )
    print(
      f"accel {accel:g} mm/s2, {e * 1000:5.1f} ms: |err| max {rows[-1]['max_abs_mm']:.2f} mm, missed {rows[-1]['missed']} of 20",
      flush=True,
    )
  return rows


def timing(renderer, camera, scene) -> dict:
  out = {"render_ms": {}, "render_whole_ms": {}}
  imaging = renderer.imaging
  for k in (1, 2, 4, 8, 16):
    ys = np.linspace(10.0, 14.0, k)
    sets = [scene.plates(float(v))[0] for v in ys]

    def whole(sets=sets):
      refl = np.mean([S._reflectance(camera, p, imaging) for p in sets], axis=0)
      return S.finish(refl, imaging, np.random.default_rng(0))

    out["render_ms"][k] = _ms_per_call(lambda ys=ys: renderer.render(list(ys)))
    out["render_whole_ms"][k] = _ms_per_call(whole)
    print(
      f"render {k:2d} instants: {out['render_ms'][k]:5.1f} ms (each instant whole: "
      f"{out['render_whole_ms'][k]:5.1f} ms)",
      flush=True,
    )
  sim = RegraspSim(EnvConfig(), 0)
  sim.reset(goal_mm=40.0)
  t = time.perf_counter()
  mujoco.mj_step(sim.m, sim.d, nstep=1000)
  out["step_nstep_us"] = (time.perf_counter() - t) * 1e3
  t = time.perf_counter()
  for _ in range(1000):
    mujoco.mj_step(sim.m, sim.d)
    _ = sim.object_mm
  out["step_single_us"] = (time.perf_counter() - t) * 1e3
  print(
    f"physics: {out['step_single_us']:.1f} us a substep one at a time (reading the object), "
    f"{out['step_nstep_us']:.1f} us with nstep (1,000 substeps)"
  )
  return out


def rolling_shutter(renderer, estimator, ys, speeds, readouts, exposures, quality) -> list:
  rows = []
  h = renderer.camera.image_size[1]
  for e in exposures:
    for v in speeds:
      for r in readouts:
        at_stamp, at_row, render_s = [], [], []
        # The last row closes at 0; the object passes each y at the frame's stamp.
        stamp = simrobot.capture_time(0.0, e, r)
        times, w = simrobot.shutter(0.0, e, r, abs(v) * (e + r), h)
        for y in ys:
          t0 = time.perf_counter()
          img = renderer.render(list(y + v * (times - stamp)), row_weights=w)
          render_s.append(time.perf_counter() - t0)
          ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
          frame = run.Frame(cv2.imdecode(jpg, cv2.IMREAD_GRAYSCALE), stamp, 0, 0.0)
          est = estimator.estimate(frame.image)
          if est.detected:
            t_seen = run.detection_time(frame, est, r)
            at_stamp.append(est.position_mm - float(y))
            at_row.append(est.position_mm - float(y + v * (t_seen - stamp)))
        a, b = np.abs(at_stamp), np.abs(at_row)
        row = {
          "speed_mm_s": v,
          "readout_ms": r * 1000.0,
          "exposure_ms": e * 1000.0,
          "detection_rate": len(a) / len(ys),
          "stamp_bias_mm": float(np.mean(at_stamp)) if a.size else math.nan,
          "stamp_p95_abs_mm": float(np.percentile(a, 95)) if a.size else math.nan,
          "stamp_max_abs_mm": float(a.max()) if a.size else math.nan,
          "row_bias_mm": float(np.mean(at_row)) if b.size else math.nan,
          "row_p95_abs_mm": float(np.percentile(b, 95)) if b.size else math.nan,
          "row_max_abs_mm": float(b.max()) if b.size else math.nan,
          "render_ms_median": float(np.median(render_s) * 1e3),
        }
        rows.append(row)
        print(
          f"{v:5.0f} mm/s readout {row['readout_ms']:4.1f} ms exposure {row['exposure_ms']:4.1f} "
          f"ms  detected {row['detection_rate']:.2f}  at the stamp: bias "
          f"{row['stamp_bias_mm']:+.2f} p95 {row['stamp_p95_abs_mm']:.2f} max "
          f"{row['stamp_max_abs_mm']:.2f} mm  at the marker's row: bias {row['row_bias_mm']:+.2f} "
          f"p95 {row['row_p95_abs_mm']:.2f} max {row['row_max_abs_mm']:.2f} mm  render "
          f"{row['render_ms_median']:.1f} ms",
          flush=True,
        )
  return rows


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--frames", type=int, default=100)
  p.add_argument("--speeds", default="0,100,200,400", help="mm/s")
  p.add_argument("--exposures-ms", default="0,5,10,20,30")
  p.add_argument("--accel-mm-s2", type=float, default=700.0)
  p.add_argument("--readouts-ms", default="0,10,20,30")
  p.add_argument("--readout-speeds", default="100,200,300", help="mm/s, the rolling-shutter table")
  p.add_argument("--readout-exposures-ms", default="0,10")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default="bench/results/motion_blur_cpu.json")
  args = p.parse_args(argv)
  cv2.setNumThreads(1)
  speeds = [float(v) for v in args.speeds.split(",")]
  exposures = [float(v) / 1000.0 for v in args.exposures_ms.split(",")]
  scene, camera = S.HandScene(), S.realsense_like_camera()
  renderer = simrobot.Renderer(scene, camera, seed=args.seed + 1)
  estimator = run.MarkerSetup.from_scene(scene).estimator(camera)
  quality = simrobot.SimRobotConfig().jpeg_quality
  ys = np.random.default_rng(args.seed).uniform(-50.0, 50.0, args.frames)
  # Pixels per mm of travel along the rail at the palm centre (the marker's image speed).
  T_cam_palm = S.invert_T(scene.T_palm_cam())
  px = S.project_points(camera, T_cam_palm, np.array([[0, 0, 30.0], [0, 1, 30.0]]))
  px_per_mm = float(np.linalg.norm(px[1] - px[0]))
  out = {
    "frames": args.frames,
    "seed": args.seed,
    "px_per_mm": px_per_mm,
    "jpeg_quality": quality,
    "command": " ".join(["python", "bench/experiments/motion_blur.py", *(argv or sys.argv[1:])]),
    "rows": constant_speed(renderer, estimator, ys, speeds, exposures, px_per_mm, quality),
    "acceleration": constant_acceleration(
      renderer, estimator, args.accel_mm_s2, exposures, quality
    ),
    "timing": timing(renderer, camera, scene),
    "rolling_shutter": rolling_shutter(
      renderer,
      estimator,
      ys,
      [float(v) for v in args.readout_speeds.split(",")],
      [float(v) / 1000.0 for v in args.readouts_ms.split(",")],
      [float(v) / 1000.0 for v in args.readout_exposures_ms.split(",")],
      quality,
    ),
  }
  io.atomic_write_json(args.out, out)
  print(f"px per mm of travel {px_per_mm:.2f}; wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
