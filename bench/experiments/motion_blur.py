"""The marker estimate of a sliding object against the camera's exposure time (motion blur).

  python bench/experiments/motion_blur.py [--frames 100] [--speeds 0,100,200,400]
    [--exposures-ms 0,5,10,20,30] [--out bench/results/motion_blur_cpu.json]

The simulated robot's camera and scene (``simrobot.Renderer``: the default hand scene, 0.9 px
optical blur, noise 2.5 grey levels), each frame exposed over the object's positions while it
slides at a constant speed (``simrobot.EXPOSURE_STEP_MM`` apart, as the robot renders them),
JPEG-encoded at the robot's quality and decoded, then estimated as the controller does
(``run.MarkerSetup.from_scene(...).estimator``). The truth is the position at the exposure's
middle, the instant the robot stamps. The same random positions (-50 to 50 mm) in every cell.
Prints detection rate and error per speed x exposure.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

import cv2
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

from regrasp_mjx.deploy import run, simrobot  # noqa: E402
from regrasp_mjx.deploy import synthetic as S  # noqa: E402


def exposure_positions(y_mid: float, speed_mm_s: float, exposure_s: float) -> list[float]:
  """Evenly spaced positions over the exposure centred on ``y_mid`` (as ``SimRobot`` samples)."""
  travel = abs(speed_mm_s) * exposure_s
  k = int(
    min(simrobot.EXPOSURE_MAX_SAMPLES, max(1, math.ceil(travel / simrobot.EXPOSURE_STEP_MM) + 1))
  )
  if k == 1:
    return [y_mid]
  return [y_mid + speed_mm_s * exposure_s * ((i + 0.5) / k - 0.5) for i in range(k)]


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--frames", type=int, default=100)
  p.add_argument("--speeds", default="0,100,200,400", help="mm/s")
  p.add_argument("--exposures-ms", default="0,5,10,20,30")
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
  rows = []
  for v in speeds:
    for e in exposures:
      errs, det = [], 0
      for y in ys:
        img = renderer.render(exposure_positions(float(y), v, e))
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        est = estimator.estimate(cv2.imdecode(jpg, cv2.IMREAD_GRAYSCALE))
        if est.detected:
          det += 1
          errs.append(est.position_mm - float(y))
      a = np.abs(errs)
      rows.append(
        {
          "speed_mm_s": v,
          "exposure_ms": e * 1000.0,
          "smear_px": v * e * px_per_mm,
          "detection_rate": det / len(ys),
          "mean_abs_mm": float(a.mean()) if det else math.nan,
          "p95_abs_mm": float(np.percentile(a, 95)) if det else math.nan,
          "bias_mm": float(np.mean(errs)) if det else math.nan,
        }
      )
      r = rows[-1]
      print(
        f"{v:6.0f} mm/s {r['exposure_ms']:5.1f} ms  smear {r['smear_px']:5.1f} px  "
        f"detected {r['detection_rate']:.2f}  |err| mean {r['mean_abs_mm']:.2f} "
        f"p95 {r['p95_abs_mm']:.2f}  bias {r['bias_mm']:+.2f} mm",
        flush=True,
      )
  out = {
    "frames": args.frames,
    "seed": args.seed,
    "px_per_mm": px_per_mm,
    "jpeg_quality": quality,
    "command": "python " + " ".join(["bench/experiments/motion_blur.py", *(argv or sys.argv[1:])]),
    "rows": rows,
  }
  path = pathlib.Path(args.out)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_suffix(path.suffix + ".tmp")
  tmp.write_text(json.dumps(out, indent=1))
  tmp.replace(path)
  print(f"px per mm of travel {px_per_mm:.2f}; wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
