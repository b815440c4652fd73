"""Closed-loop acceptance bench: controller and simulated robot as two processes over loopback UDP.

  python bench/deploy_loop.py --policy policies/gail_cuboid.npz --object cuboid --trials 50 \\
    --camera-fps 30 --camera-latency-ms 30

For each grip rule in ``--grip-lead-s`` (0: grip on the estimate, the paper's rule; 0.3: grip
once the position predicted over the measured latency plus 0.3 s, the fingers' closing and the
slide while they clamp, has reached the goal's window; extrapolated as ``--grip-model`` says:
constant velocity, constant acceleration fitted over ``--fit-frames`` detections, or ``tilt``,
the rail's slide from the wrist's angle, which aims at the goal itself), it runs
``python -m regrasp_mjx.deploy.simrobot`` and ``python -m regrasp_mjx.deploy.run`` as separate
processes (with ``--pin``, on cores 1 and 0 through ``taskset``), ``--trials`` random-goal
trials at the given camera rate and latency (0 skips them), then ``--grid-trials`` trials per
cell of ``--grid-fps`` x ``--grid-latency-ms`` (0 skips the grid). Every cell uses the same
seeds, so the same goals. It prints the success rates (the controller's own, from its
estimates, and the truth from the simulated robot's trial log), a table of true success
against camera rate and latency, and the controller's loop time from its CSV log: per
control tick, the tick itself plus decoding and estimating the frames that arrived since the
previous one, as this thread's CPU time (``time.thread_time``: one core, not counting time
spent descheduled) and as wall time. Results go to ``--out`` as JSON, with the load average.

``--exposure-ms`` (comma-separated) repeats the headline for each camera exposure time: the
robot averages each frame over the object's positions while the shutter is open (motion blur)
and stamps it at the exposure's middle; the grid uses the first. ``--readout-ms`` (comma-separated)
repeats it for each rolling-shutter readout time (top row to bottom row; the robot exposes the
rows one after another and stamps the frame at its middle row), the controller told the same
readout (``--readout-s``, each detection timed at its marker's row) unless
``--no-readout-correction``; the grid uses the first.

``--realtime-factor`` runs both processes on a clock that many times faster than the wall.
Compute (rendering, JPEG, estimation) and any time a process waits for a CPU take fixed wall
time, so they add ``factor`` times as many simulated milliseconds of latency: on a machine
shared with other work, 0.5 makes the loop see latencies closer to the configured ones (each
cell reports the median latency it measured).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import pathlib
import platform
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from regrasp_mjx import cmdline, io
from regrasp_mjx.deploy.run import GRIP_MODELS, ControllerConfig, add_slide_args

REPO = pathlib.Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _pinned(cmd: list[str], core: int | None) -> list[str]:
  if core is None or shutil.which("taskset") is None:
    return cmd
  return ["taskset", "-c", str(core), *cmd]


def run_cell(
  args,
  *,
  fps: float,
  latency_ms: float,
  trials: int,
  lead: float,
  work: pathlib.Path,
  exposure_ms: float = 0.0,
  readout_ms: float = 0.0,
) -> dict:
  """One configuration: ``trials`` trials; returns rates, errors and loop-time statistics."""
  work.mkdir(parents=True, exist_ok=True)
  pin = args.pin
  k = args.realtime_factor
  # The marker is up to a frame period plus the latency (plus processing) old just before each
  # new frame (a frame is stamped at its middle row's exposure middle); a hold time below that
  # holds the wrist on every frame.
  age_ms = latency_ms + (exposure_ms + readout_ms) / 2
  hold_s = args.hold_s or max(0.1, 1.0 / fps + age_ms / 1000.0 + 0.03)
  readout_s = 0.0 if args.no_readout_correction else readout_ms / 1000.0
  robot_cmd = [
    sys.executable,
    "-m",
    "regrasp_mjx.deploy.simrobot",
    "--port=0",
    "--camera-port=0",
    f"--object={args.object}",
    f"--camera-fps={fps}",
    f"--camera-latency-ms={latency_ms}",
    f"--exposure-ms={exposure_ms}",
    f"--readout-ms={readout_ms}",
    f"--seed={args.seed}",
    f"--realtime-factor={k}",
    f"--write-setup={work}",
    f"--trial-log={work / 'truth.csv'}",
    f"--duration-s={trials * 12 + 60}",
  ]
  if args.grip_latency_s:
    robot_cmd.append(f"--grip-latency-s={args.grip_latency_s}")
  if args.static_friction_ratio != 1.0:
    robot_cmd.append(f"--static-friction-ratio={args.static_friction_ratio}")
  if args.wrist_offset_rad:
    robot_cmd.append(f"--wrist-offset-rad={args.wrist_offset_rad}")
  if args.friction:
    robot_cmd.append(f"--friction={args.friction}")
  if args.mass_g:
    robot_cmd.append(f"--mass-g={args.mass_g}")
  robot = subprocess.Popen(
    _pinned(robot_cmd, 1 if pin else None),
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
    env=ENV,
  )
  try:
    ready, _, _ = select.select([robot.stdout], [], [], 60)
    if not ready:
      raise RuntimeError("simrobot did not start")
    parts = robot.stdout.readline().split()
    addr, cam = parts[2], parts[4]
    ctrl_cmd = [
      sys.executable,
      "-m",
      "regrasp_mjx.deploy.run",
      f"--policy={args.policy}",
      f"--robot={addr}",
      f"--camera=udp:{cam}",
      f"--calibration={work / 'camera.json'}",
      f"--marker={work / 'marker.json'}",
      f"--trials={trials}",
      f"--seed={args.seed}",
      f"--log={work / 'log.csv'}",
      f"--summary={work / 'summary.jsonl'}",
      f"--kp={args.kp}",
      f"--ki={args.ki}",
      f"--hold-s={hold_s}",
      f"--grip-lead-s={lead}",
      f"--grip-model={args.grip_model}",
      f"--grip-lead-gain={args.grip_lead_gain}",
      f"--fit-frames={args.fit_frames}",
      f"--slide-noise-mm={args.slide_noise_mm}",
      f"--slide-ratio-max={args.slide_ratio_max}",
      f"--slide-ratio={args.slide_ratio}",
      f"--readout-s={readout_s}",
      f"--realtime-factor={k}",
      "--reset-after-stop",
    ]
    if args.slide_friction is not None:
      ctrl_cmd.append(f"--slide-friction={args.slide_friction}")
    if args.slide_learn:
      ctrl_cmd.append("--slide-learn")
    t0 = time.monotonic()
    ctrl = subprocess.run(
      _pinned(ctrl_cmd, 0 if pin else None),
      capture_output=True,
      text=True,
      env=ENV,
      timeout=trials * 12 / k + 120,
    )
    wall = time.monotonic() - t0
    if ctrl.returncode != 0:
      raise RuntimeError(f"controller exit {ctrl.returncode}: {ctrl.stderr[-2000:]}")
  finally:
    robot.send_signal(signal.SIGTERM)
    try:
      robot.communicate(timeout=30)
    except subprocess.TimeoutExpired:
      robot.kill()
      robot.communicate()
  summaries = [json.loads(line) for line in (work / "summary.jsonl").read_text().splitlines()]
  with open(work / "truth.csv") as f:
    truth = list(csv.DictReader(f))
  with open(work / "log.csv") as f:
    rows = list(csv.DictReader(f))
  return stats(summaries, truth, rows) | {
    "fps": fps,
    "latency_ms": latency_ms,
    "exposure_ms": exposure_ms,
    "readout_ms": readout_ms,
    "controller_readout_s": readout_s,
    "grip_lead_s": lead,
    "grip_model": args.grip_model,
    "fit_frames": args.fit_frames,
    "slide_friction": args.slide_friction,
    "slide_noise_mm": args.slide_noise_mm,
    "slide_ratio_max": args.slide_ratio_max,
    "slide_ratio": args.slide_ratio,
    "slide_learn": args.slide_learn,
    "grip_lead_gain": args.grip_lead_gain,
    "robot_grip_latency_s": args.grip_latency_s,
    "robot_static_friction_ratio": args.static_friction_ratio,
    "robot_wrist_offset_rad": args.wrist_offset_rad,
    "hold_s": hold_s,
    "trials": trials,
    "wall_s": wall,
  }


def _offset(t: dict) -> float:
  """The truth row's final position past its goal along the travel from the start (0 mm)."""
  goal = float(t["goal_mm"])
  return round(math.copysign(1.0, goal) * (float(t["final_mm"]) - goal), 2)


def _f(rows, key) -> np.ndarray:
  return np.array([float(r[key]) for r in rows])


def stats(summaries: list[dict], truth: list[dict], rows: list[dict]) -> dict:
  """Rates and errors per cell; loop times in wall seconds."""
  n = len(summaries)
  if len(truth) != n:  # one truth row per RESET that started a trial; a mismatch is a bug
    raise RuntimeError(f"{n} trial summaries but {len(truth)} truth rows")
  true_ok = np.array([t["success"] == "True" for t in truth[:n]])
  gripped = np.array([t["gripped"] == "True" for t in truth[:n]])
  err = _f(truth[:n], "final_error_mm")
  over = _f(truth[:n], "overshoot_mm")
  loop = _f(rows, "tick_s") + _f(rows, "frame_s")
  loop_cpu = _f(rows, "tick_cpu_s") + _f(rows, "frame_cpu_s")
  tick = _f(rows, "tick_s")
  nf = _f(rows, "frames")
  per_frame = _f(rows, "frame_s")[nf > 0] / nf[nf > 0]
  per_frame_cpu = _f(rows, "frame_cpu_s")[nf > 0] / nf[nf > 0]
  lat = _f(rows, "frame_latency_s")
  tg = [s["time_to_grip_s"] for s in summaries if s["gripped"]]
  return {
    "success": float(np.mean([s["success"] for s in summaries])),
    "true_success": float(true_ok.mean()),
    "gripped": float(gripped.mean()),
    "stopped": int(sum(s["outcome"] == "stopped" for s in summaries)),
    # Per trial, in order: the lead it gripped with (learnt with --grip-lead-gain) and the truth.
    "trial_grip_lead_s": [s["grip_lead_s"] for s in summaries],
    "trial_true_success": [int(v) for v in true_ok],
    # The controller's outcome (with the stop's reason), the truth's final position past the
    # goal along the travel (negative: short of it) and the tilt model's fitted friction.
    "trial_outcome": [
      s["outcome"] + (f":{s['stop_reason']}" if s.get("stop_reason") else "") for s in summaries
    ],
    "trial_true_offset_mm": [_offset(t) for t in truth[:n]],
    "trial_slide_friction": [s.get("slide_friction", float("nan")) for s in summaries],
    "trial_slide_ratio": [s.get("slide_ratio", float("nan")) for s in summaries],
    "true_final_error_mm_median": float(np.median(err)),
    "true_overshoot_mm_mean": float(over.mean()),
    "time_to_grip_s_mean": float(np.mean(tg)) if tg else float("nan"),
    "estimate_vs_truth_mm_median": float(
      np.nanmedian(
        [
          abs(s["final_error_mm"] - float(t["final_error_mm"]))
          for s, t in zip(summaries, truth, strict=True)
        ]
      )
    ),
    "loop_ms_median": float(np.median(loop) * 1e3),
    "loop_ms_p99": float(np.percentile(loop, 99) * 1e3),
    "loop_cpu_ms_median": float(np.median(loop_cpu) * 1e3),
    "loop_cpu_ms_p99": float(np.percentile(loop_cpu, 99) * 1e3),
    "loop_cpu_ms_max": float(loop_cpu.max() * 1e3),
    "tick_ms_median": float(np.median(tick) * 1e3),
    "tick_ms_p99": float(np.percentile(tick, 99) * 1e3),
    "frame_ms_median": float(np.median(per_frame) * 1e3) if per_frame.size else float("nan"),
    "frame_ms_p99": float(np.percentile(per_frame, 99) * 1e3) if per_frame.size else float("nan"),
    "frame_cpu_ms_median": float(np.median(per_frame_cpu) * 1e3) if nf.any() else float("nan"),
    "frame_cpu_ms_p99": float(np.percentile(per_frame_cpu, 99) * 1e3) if nf.any() else float("nan"),
    "tick_cpu_ms_median": float(np.median(_f(rows, "tick_cpu_s")) * 1e3),
    "tick_cpu_ms_p99": float(np.percentile(_f(rows, "tick_cpu_s"), 99) * 1e3),
    "frame_latency_ms_median": float(np.nanmedian(lat) * 1e3),
    "hold_ticks_frac": float(np.mean([r["mode"] == "hold" for r in rows])),
    "ticks": len(rows),
  }


def _floats(text: str) -> list[float]:
  return [float(v) for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--policy", required=True)
  p.add_argument("--object", default="cuboid")
  p.add_argument("--trials", type=int, default=50)
  p.add_argument("--camera-fps", type=float, default=30.0)
  p.add_argument("--camera-latency-ms", type=float, default=30.0)
  p.add_argument(
    "--exposure-ms",
    default="0",
    help="headline exposure times (motion blur), comma-separated; the grid uses the first",
  )
  p.add_argument(
    "--readout-ms",
    default="0",
    help="headline rolling-shutter readout times, comma-separated (0: a global shutter); the "
    "grid uses the first",
  )
  p.add_argument(
    "--no-readout-correction",
    action="store_true",
    help="do not tell the controller the readout (its detections keep the frames' stamps)",
  )
  p.add_argument("--grid-fps", default="15,30,60")
  p.add_argument("--grid-latency-ms", default="0,30,60")
  p.add_argument("--grid-trials", type=int, default=10, help="per cell; 0 skips the grid")
  p.add_argument("--grip-lead-s", default="0,0.3", help="grip rules to compare")
  p.add_argument(
    "--grip-model",
    choices=GRIP_MODELS,
    default=ControllerConfig.grip_model,
    help="the leads' extrapolation (the controller's --grip-model)",
  )
  p.add_argument(
    "--fit-frames", type=int, default=ControllerConfig.fit_frames, help="the accel model's window"
  )
  p.add_argument(
    "--grip-lead-gain",
    type=float,
    default=ControllerConfig.grip_lead_gain,
    help="learn the lead from trial to trial, starting from each --grip-lead-s (the "
    "controller's --grip-lead-gain; 0: fixed leads)",
  )
  add_slide_args(p, ControllerConfig())  # the controller's flags, passed on to it
  p.add_argument("--kp", type=float, default=0.1)
  p.add_argument("--ki", type=float, default=2.0, help="integral gain (grip and return), 1/s")
  p.add_argument(
    "--hold-s",
    type=float,
    default=0.0,
    help="controller hold time (0: max(0.1, frame period + latency + 30 ms) per cell)",
  )
  p.add_argument(
    "--grip-latency-s",
    type=float,
    default=0.0,
    help="the simulated robot's delay from a grip command to its fingers starting to close "
    "(simrobot's --grip-latency-s)",
  )
  p.add_argument(
    "--static-friction-ratio",
    type=float,
    default=1.0,
    help="the simulated object's static over sliding friction (simrobot's "
    "--static-friction-ratio; default 1)",
  )
  p.add_argument(
    "--wrist-offset-rad",
    type=float,
    default=0.0,
    help="the simulated wrist encoder's zero off level (simrobot's --wrist-offset-rad)",
  )
  p.add_argument("--friction", help="LO,HI per-trial friction (default nominal)")
  p.add_argument("--mass-g", help="LO,HI per-trial mass (default nominal)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--realtime-factor", type=float, default=1.0)
  p.add_argument(
    "--pin",
    action="store_true",
    help="pin the controller to core 0 and the robot to core 1 (on an idle machine only: on a "
    "loaded one a pinned process shares its core with the load instead of migrating)",
  )
  p.add_argument("--keep", help="write each cell's logs (truth, tick CSV, summaries) here")
  p.add_argument("--out", default=str(REPO / "bench" / "results" / "deploy_loop.json"))
  args = p.parse_args(argv)
  args.policy = str(pathlib.Path(args.policy).resolve())
  leads = _floats(args.grip_lead_s)
  result = {
    "command": " ".join(["python", "bench/deploy_loop.py", *(argv or sys.argv[1:])]),
    "date": datetime.date.today().isoformat(),
    "host": {
      "machine": platform.machine(),
      "processor": cmdline.cpu_description(),
      "cores": os.cpu_count(),
    },
    "python": platform.python_version(),
    "load_average_start": os.getloadavg(),
    "headline": [],
    "grid": [],
  }
  with tempfile.TemporaryDirectory() as tmp:
    tmp = pathlib.Path(args.keep) if args.keep else pathlib.Path(tmp)
    exposures, readouts = _floats(args.exposure_ms), _floats(args.readout_ms)
    headline = [(e, r, lead) for e in exposures for r in readouts for lead in leads]
    for exposure, readout, lead in headline if args.trials > 0 else []:
      c = run_cell(
        args,
        fps=args.camera_fps,
        latency_ms=args.camera_latency_ms,
        trials=args.trials,
        lead=lead,
        work=tmp / f"headline_{exposure}_{readout}_{lead}",
        exposure_ms=exposure,
        readout_ms=readout,
      )
      result["headline"].append(c)
      print(
        f"grip lead {lead:g} s ({args.grip_model}), {args.camera_fps:g} fps, {args.camera_latency_ms:g} ms, "
        f"exposure {exposure:g} ms, readout {readout:g} ms"
        f"{' (not corrected)' if readout and args.no_readout_correction else ''}: "
        f"success {c['true_success']:.2f} (controller's estimate {c['success']:.2f}, "
        f"gripped {c['gripped']:.2f}) over {c['trials']} trials; final error median "
        f"{c['true_final_error_mm_median']:.1f} mm, overshoot mean {c['true_overshoot_mm_mean']:.1f} "
        f"mm; loop CPU {c['loop_cpu_ms_median']:.2f} ms median, {c['loop_cpu_ms_p99']:.2f} ms "
        f"p99, wall {c['loop_ms_median']:.2f} / {c['loop_ms_p99']:.2f} ms "
        f"(tick {c['tick_ms_median']:.3f}/{c['tick_ms_p99']:.3f}, frame "
        f"{c['frame_ms_median']:.2f}/{c['frame_ms_p99']:.2f}); frame latency "
        f"{c['frame_latency_ms_median']:.1f} ms; {c['wall_s']:.0f} s",
        flush=True,
      )
      if args.grip_model == "tilt":  # the fitted friction, trial by trial
        print("  friction " + " ".join(f"{v:.3f}" for v in c["trial_slide_friction"]), flush=True)
        if args.slide_ratio_max > 1:
          print("  ratio " + " ".join(f"{v:.2f}" for v in c["trial_slide_ratio"]), flush=True)
      if args.grip_lead_gain > 0:  # the learnt lead, and the truth, trial by trial
        print(
          "  leads "
          + " ".join(f"{v:.3f}" for v in c["trial_grip_lead_s"])
          + "\n  true  "
          + " ".join(f"{v:5d}" for v in c["trial_true_success"]),
          flush=True,
        )
    if args.grid_trials > 0:
      fpss, lats = _floats(args.grid_fps), _floats(args.grid_latency_ms)
      for lead in leads:
        for fps in fpss:
          for lat in lats:
            c = run_cell(
              args,
              fps=fps,
              latency_ms=lat,
              trials=args.grid_trials,
              lead=lead,
              work=tmp / f"grid_{lead}_{fps}_{lat}",
              exposure_ms=exposures[0],
              readout_ms=readouts[0],
            )
            result["grid"].append(c)
            print(
              f"  lead {lead:g} s {fps:g} fps {lat:g} ms: success {c['true_success']:.2f} "
              f"(gripped {c['gripped']:.2f}, overshoot {c['true_overshoot_mm_mean']:.1f} mm, "
              f"latency {c['frame_latency_ms_median']:.0f} ms, holds {c['hold_ticks_frac']:.2f}, "
              f"stopped {c['stopped']})",
              flush=True,
            )
        print(f"\ntrue success, grip lead {lead:g} s ({args.grid_trials} trials per cell)")
        print("| fps \\ latency | " + " | ".join(f"{v:g} ms" for v in lats) + " |")
        print("|---|" + "---|" * len(lats))
        for fps in fpss:
          cells = [
            g
            for g in result["grid"]
            if g["grip_lead_s"] == lead and g["fps"] == fps and g["latency_ms"] in lats
          ]
          print(f"| {fps:g} | " + " | ".join(f"{g['true_success']:.2f}" for g in cells) + " |")
  result["load_average_end"] = os.getloadavg()
  out = io.atomic_write_json(args.out, result)
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
