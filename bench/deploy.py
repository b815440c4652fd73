"""Deployment benchmark on one CPU core: marker accuracy and rate, QR rate, numpy policy rate.

Synthetic frames (``regrasp_mjx.deploy.synthetic``) at 640x480 with a RealSense-like camera,
the paper-sized marker plate (87 x 62 mm, 50 mm pattern), camera 0.25-0.6 m from the palm,
tilted 0-45 degrees, noise sigma 2-3 grey levels, blur sigma 0.8-1 px. Rendering is not timed.

  taskset -c 0 python bench/deploy.py                       # the reported run
  taskset -c 0 python bench/deploy.py --frames 100 --quick  # a smoke run

Prints a table and writes JSON (``--out``, default ``bench/results/deploy_cpu.json``).
"""

from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import platform
import sys
import tempfile
import time

import cv2
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from regrasp_mjx import cmdline, io  # noqa: E402
from regrasp_mjx.deploy import synthetic as S  # noqa: E402
from regrasp_mjx.deploy.marker import MarkerEstimator  # noqa: E402
from regrasp_mjx.deploy.policy import load_policy, save_policy  # noqa: E402

CAM = S.realsense_like_camera()


def random_case(rng: np.random.Generator, kind: str, reference: bool):
  scene = S.HandScene(
    distance_mm=rng.uniform(250, 600),
    tilt_deg=rng.uniform(0, 45),
    azimuth_deg=rng.uniform(-180, 180),
    roll_deg=rng.uniform(-30, 30),
    marker_kind=kind,
    reference_marker_id=3 if reference else None,
  )
  imaging = S.Imaging(
    noise_sigma=rng.uniform(2, 3),
    blur_sigma_px=rng.uniform(0.8, 1.0),
    gradient=(rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)),
  )
  return scene, rng.uniform(-60, 60), imaging


def make_estimator(scene: S.HandScene, reference: bool = False, **kw) -> MarkerEstimator:
  if reference:
    kw.update(
      reference_marker_id=scene.reference_marker_id,
      reference_size_mm=scene.reference_size_mm,
      reference_T_palm_marker=np.array(scene.reference_T_palm_marker),
    )
  else:
    kw.setdefault("palm_from_camera", scene.T_palm_cam())
  return MarkerEstimator(
    CAM,
    scene.marker_size_mm,
    kw.pop("marker_id", scene.marker_id),
    scene.marker_kind,
    marker_offset_mm=scene.marker_offset_mm,
    **kw,
  )


def stats(errors: list[float], n_visible: int, n_detected: int) -> dict:
  a = np.abs(np.asarray(errors))
  out = {"frames_visible": n_visible, "detected": n_detected}
  out["detection_rate"] = n_detected / max(n_visible, 1)
  if len(a):
    out.update(
      mean_abs_mm=float(a.mean()),
      p50_abs_mm=float(np.percentile(a, 50)),
      p95_abs_mm=float(np.percentile(a, 95)),
      max_abs_mm=float(a.max()),
      bias_mm=float(np.mean(errors)),
    )
  return out


def accuracy(n: int, seed: int, kind: str, reference: bool, variants: dict) -> dict:
  """Accuracy of each estimator variant on the same ``n`` random frames with the marker in view."""
  rng = np.random.default_rng(seed)
  per = {k: {"errors": [], "det": 0, "by_distance": {}} for k in variants}
  visible = 0
  bins = [(250, 350), (350, 450), (450, 600)]
  reasons: dict[str, dict[str, int]] = {k: {} for k in variants}
  while visible < n:
    scene, y, imaging = random_case(rng, kind, reference)
    frame, truth = S.render_hand(CAM, scene, y, imaging, rng)
    if not truth["marker_in_view"] or (reference and not truth["reference_in_view"]):
      continue
    visible += 1
    b = next(f"{lo}-{hi}" for lo, hi in bins if lo <= scene.distance_mm <= hi)
    for name, kw in variants.items():
      e = make_estimator(scene, reference, **kw).estimate(frame)
      d = per[name]["by_distance"].setdefault(b, {"errors": [], "n": 0, "det": 0})
      d["n"] += 1
      if e.detected:
        per[name]["det"] += 1
        per[name]["errors"].append(e.position_mm - y)
        d["det"] += 1
        d["errors"].append(e.position_mm - y)
      else:
        reasons[name][e.reason] = reasons[name].get(e.reason, 0) + 1
  out = {}
  for name, p in per.items():
    out[name] = stats(p["errors"], visible, p["det"])
    out[name]["by_distance_mm"] = {
      b: stats(d["errors"], d["n"], d["det"]) for b, d in sorted(p["by_distance"].items())
    }
    out[name]["not_detected_reasons"] = reasons[name]
  return out


def sensitivity(n: int, seed: int) -> dict:
  """Position error when the calibration the estimator uses is off (the frames are exact)."""
  from regrasp_mjx.deploy.calibrate import CameraCalibration

  rng = np.random.default_rng(seed)
  K = CAM.K.copy()
  K[0, 0] *= 1.01
  K[1, 1] *= 1.01
  cams = {"exact": CAM, "focal +1%": CameraCalibration(K, CAM.dist, CAM.image_size)}
  errs: dict[str, list] = {k: [] for k in (*cams, "extrinsic 0.5 deg")}
  visible = 0
  while visible < n:
    scene, y, imaging = random_case(rng, "aruco", False)
    frame, truth = S.render_hand(CAM, scene, y, imaging, rng)
    if not truth["marker_in_view"]:
      continue
    visible += 1
    for name, cam in cams.items():
      e = MarkerEstimator(
        cam,
        scene.marker_size_mm,
        scene.marker_id,
        palm_from_camera=scene.T_palm_cam(),
        marker_offset_mm=scene.marker_offset_mm,
      ).estimate(frame)
      if e.detected:
        errs[name].append(e.position_mm - y)
    # The camera's orientation on the palm off by 0.5 degrees about its x axis.
    tilted = scene.T_palm_cam() @ S.make_T(S.rot_x(0.5))
    e = make_estimator(scene, palm_from_camera=tilted).estimate(frame)
    if e.detected:
      errs["extrinsic 0.5 deg"].append(e.position_mm - y)
  return {k: stats(v, visible, len(v)) for k, v in errs.items()}


def false_positives(n: int, seed: int) -> dict:
  """Frames without the object's marker: the palm alone, and a marker of another id."""
  rng = np.random.default_rng(seed)
  hits = 0
  for i in range(n):
    scene, y, imaging = random_case(rng, "aruco", False)
    if i % 2:
      frame = S.render(CAM, scene.plates(y)[0][:-1], imaging, rng)  # everything but the marker
      est = make_estimator(scene)
    else:
      frame, _ = S.render_hand(CAM, scene, y, imaging, rng)
      est = make_estimator(scene, marker_id=scene.marker_id + 1)  # looks for another id
    e = est.estimate(frame)
    hits += bool(e.detected or e.position_mm is not None)
  return {"frames": n, "reported_detected": hits}


def qr_payload_rate(n: int, seed: int) -> dict:
  """How often the payload is read when a QR code is acquired (full-frame search)."""
  rng = np.random.default_rng(seed)
  ok = visible = 0
  while visible < n:
    scene, y, imaging = random_case(rng, "qr", False)
    frame, truth = S.render_hand(CAM, scene, y, imaging, rng)
    if not truth["marker_in_view"]:
      continue
    visible += 1
    ok += make_estimator(scene, payload=scene.marker_payload).estimate(frame).detected
  return {"frames_visible": visible, "detected_with_payload_check": ok, "rate": ok / visible}


def sliding_sequences(kind: str, frames_per_seq: int, seed: int) -> list:
  """Frames of the object sliding the whole rail (-60..60 mm) under three camera setups."""
  rng = np.random.default_rng(seed)
  seqs = []
  for dist, tilt, az in ((300, 30, 20), (450, 35, -30), (600, 25, 160)):
    scene = S.HandScene(distance_mm=dist, tilt_deg=tilt, azimuth_deg=az, marker_kind=kind)
    ys = np.linspace(-60, 60, frames_per_seq)
    imaging = S.Imaging(noise_sigma=2.5, blur_sigma_px=0.9)
    frames = [S.render_hand(CAM, scene, y, imaging, rng) for y in ys]
    seqs.append((scene, ys, frames))
  return seqs


def throughput(seqs: list, track: bool, repeats: int) -> dict:
  """Frames/s of ``estimate`` over the sequences (best of ``repeats`` passes), and accuracy."""
  best, errors, det, visible = np.inf, [], 0, 0
  for r in range(repeats):
    total, count = 0.0, 0
    for scene, ys, frames in seqs:
      est = make_estimator(scene, track=track)
      for y, (frame, truth) in zip(ys, frames, strict=True):
        t0 = time.perf_counter()
        e = est.estimate(frame)
        total += time.perf_counter() - t0
        count += 1
        if r == 0 and truth["marker_in_view"]:
          visible += 1
          if e.detected:
            det += 1
            errors.append(e.position_mm - y)
    best = min(best, total / count)
  return {"frames_per_s": 1.0 / best, "ms_per_frame": best * 1e3, **stats(errors, visible, det)}


def detect_only_rate(seqs: list, repeats: int) -> float:
  """Frames/s of bare full-frame ``ArucoDetector.detectMarkers`` (no refinement or pose)."""
  det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
  frames = [f for _, _, fs in seqs for f, _ in fs]
  best = np.inf
  for _ in range(repeats):
    t0 = time.perf_counter()
    for f in frames:
      det.detectMarkers(f)
    best = min(best, (time.perf_counter() - t0) / len(frames))
  return 1.0 / best


def policy_rate(calls: int) -> dict:
  rng = np.random.default_rng(0)
  dims = [4, 128, 128, 3]
  layers = [
    (rng.normal(size=(a, b)) / np.sqrt(a), rng.normal(size=b) * 0.1)
    for a, b in zip(dims[:-1], dims[1:], strict=True)
  ]
  meta = {
    "obs_names": ["wrist_angle_rad", "object_pos_mm", "goal_pos_mm", "distance_mm"],
    "obs_units": ["rad", "mm", "mm", "mm"],
    "actions": ["hold", "+0.01 rad", "-0.01 rad"],
    "ctrl_dt_s": 0.05,
    "wrist_step_rad": 0.01,
    "algo": "random",
    "config": {},
  }
  with tempfile.TemporaryDirectory() as d:
    pol = load_policy(
      save_policy(pathlib.Path(d) / "p.npz", layers, [0, 0, 50, 50], [0.3, 40, 40, 40], 5.0, meta)
    )
  obs = rng.normal([0, 0, 50, 50], [0.3, 40, 40, 40], size=(1000, 4))
  for o in obs[:100]:  # warm up
    pol.act(o)
  best = np.inf
  for _ in range(3):
    t0 = time.perf_counter()
    for i in range(calls):
      pol.act(obs[i % 1000])
    best = min(best, (time.perf_counter() - t0) / calls)
  batch = rng.normal(size=(1024, 4))
  t0 = time.perf_counter()
  for _ in range(50):
    pol.act(batch)
  batch_rate = 50 * 1024 / (time.perf_counter() - t0)
  return {
    "layers": dims,
    "single_obs_actions_per_s": 1.0 / best,
    "us_per_action": best * 1e6,
    "batch_1024_obs_per_s": batch_rate,
  }


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--out", default="bench/results/deploy_cpu.json")
  ap.add_argument("--frames", type=int, default=400, help="random frames per accuracy study")
  ap.add_argument("--seq-frames", type=int, default=150, help="frames per sliding sequence")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--quick", action="store_true", help="fewer repeats and policy calls")
  args = ap.parse_args()
  cv2.setNumThreads(1)
  repeats = 1 if args.quick else 3
  t_start = time.time()

  res: dict = {
    "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
    "command": " ".join(["python", *sys.argv]),
    "machine": {
      "platform": platform.platform(),
      "processor": cmdline.cpu_description(),
      "cpu_affinity": sorted(os.sched_getaffinity(0)),
      "cv2_threads": cv2.getNumThreads(),
      "python": platform.python_version(),
      "numpy": np.__version__,
      "opencv": cv2.__version__,
    },
    "setup": {
      "image": list(CAM.image_size),
      "fx_px": CAM.fx,
      "dist": CAM.dist.tolist(),
      "marker": "ArUco DICT_4X4_50 / QR v1, 50 mm pattern on an 87x62 mm plate",
      "distance_mm": [250, 600],
      "tilt_deg": [0, 45],
      "noise_sigma": [2, 3],
      "blur_sigma_px": [0.8, 1.0],
    },
  }
  print("accuracy (ArUco, extrinsic palm_from_camera) ...", flush=True)
  res["aruco_accuracy"] = accuracy(
    args.frames,
    args.seed,
    "aruco",
    False,
    {"edges": {}, "subpix": {"refine": "subpix"}, "none": {"refine": "none"}},
  )
  print("accuracy (ArUco, reference marker on the palm) ...", flush=True)
  res["aruco_reference_accuracy"] = accuracy(
    args.frames // 2, args.seed + 1, "aruco", True, {"edges": {}}
  )
  print("accuracy (QR) ...", flush=True)
  res["qr_accuracy"] = accuracy(args.frames // 2, args.seed + 2, "qr", False, {"edges": {}})
  res["qr_payload"] = qr_payload_rate(min(100, args.frames // 4), args.seed + 3)
  res["calibration_sensitivity"] = sensitivity(min(100, args.frames // 4), args.seed + 7)
  res["false_positives"] = false_positives(min(200, args.frames // 2), args.seed + 4)

  print("throughput ...", flush=True)
  aruco_seqs = sliding_sequences("aruco", args.seq_frames, args.seed + 5)
  qr_seqs = sliding_sequences("qr", args.seq_frames, args.seed + 6)
  res["aruco_full_frame"] = throughput(aruco_seqs, track=False, repeats=repeats)
  res["aruco_tracked"] = throughput(aruco_seqs, track=True, repeats=repeats)
  res["aruco_detect_only_fps"] = detect_only_rate(aruco_seqs, repeats)
  res["qr_full_frame"] = throughput(qr_seqs, track=False, repeats=repeats)
  res["qr_tracked"] = throughput(qr_seqs, track=True, repeats=repeats)
  print("policy ...", flush=True)
  res["policy"] = policy_rate(20_000 if args.quick else 200_000)
  res["wall_s"] = time.time() - t_start

  out = io.atomic_write_json(args.out, res)
  print_table(res)
  print(f"wrote {out}")


def print_table(r: dict) -> None:
  m = r["machine"]
  print(
    f"\n{r['date']}  {m['processor']}  cores {m['cpu_affinity']}  cv2 threads {m['cv2_threads']}"
  )
  rows = [
    (
      "ArUco detect+refine+pose, full frame (frames/s)",
      f"{r['aruco_full_frame']['frames_per_s']:.0f}",
    ),
    (
      "ArUco detect+refine+pose, ROI-tracked (frames/s)",
      f"{r['aruco_tracked']['frames_per_s']:.0f}",
    ),
    ("ArUco detectMarkers alone, full frame (frames/s)", f"{r['aruco_detect_only_fps']:.0f}"),
    ("QR detect+refine+pose, full frame (frames/s)", f"{r['qr_full_frame']['frames_per_s']:.0f}"),
    ("QR detect+refine+pose, ROI-tracked (frames/s)", f"{r['qr_tracked']['frames_per_s']:.0f}"),
    (
      "numpy policy 4-128-128-3, one obs (actions/s)",
      f"{r['policy']['single_obs_actions_per_s']:.0f}",
    ),
    ("numpy policy, batches of 1024 (obs/s)", f"{r['policy']['batch_1024_obs_per_s']:.0f}"),
  ]
  for key, label in (
    ("aruco_accuracy", "ArUco"),
    ("aruco_reference_accuracy", "ArUco, reference marker"),
    ("qr_accuracy", "QR"),
  ):
    for variant, s in r[key].items():
      tag = f"{label} [{variant}], {s['frames_visible']} frames"
      rows.append((f"{tag}: detected", f"{100 * s['detection_rate']:.1f}%"))
      if "mean_abs_mm" in s:
        rows.append(
          (
            f"{tag}: |error| mean/p95/max mm",
            f"{s['mean_abs_mm']:.3f}/{s['p95_abs_mm']:.3f}/{s['max_abs_mm']:.3f}",
          )
        )
  for key in ("aruco_tracked", "qr_tracked"):
    s = r[key]
    rows.append((f"{key} sliding sequences: detected", f"{100 * s['detection_rate']:.1f}%"))
  for name, s in r["calibration_sensitivity"].items():
    if "mean_abs_mm" in s:
      rows.append(
        (
          f"ArUco with calibration {name}: |error| mean/p95 mm",
          f"{s['mean_abs_mm']:.3f}/{s['p95_abs_mm']:.3f}",
        )
      )
  q = r["qr_payload"]
  rows.append(
    (f"QR payload read on acquisition, {q['frames_visible']} frames", f"{100 * q['rate']:.1f}%")
  )
  fp = r["false_positives"]
  rows.append(
    (
      f"frames without the marker reported detected (of {fp['frames']})",
      str(fp["reported_detected"]),
    )
  )
  width = max(len(a) for a, _ in rows)
  for a, b in rows:
    print(f"{a:{width}s}  {b:>20s}")


if __name__ == "__main__":
  main()
