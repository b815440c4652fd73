"""Teleoperation: a glove streamer, a keyboard fallback, and a demonstration recorder.

The paper's operator wears a data glove whose wrist angle drives the hand in simulation while
state-action pairs are recorded. Here the glove is anything that yields wrist targets; they go
out as GLOVE messages (``docs/PROTOCOL.md``) to a recorder or a simulated robot::

  python -m regrasp_mjx.deploy.teleop record --out demos/my.npz --episodes 6 --port 5700
  python -m regrasp_mjx.deploy.teleop glove --robot 127.0.0.1:5700 --source csv:targets.csv
  python -m regrasp_mjx.deploy.teleop keyboard --robot 127.0.0.1:5700

Sources: ``sweep`` (a scripted triangle sweep), ``csv:PATH`` (rows ``t_s, wrist_target_rad[,
grip]``, held until the next row), a Python callable ``source(t_s) -> (target_rad, grip) |
None`` through ``stream_glove``, or the keyboard: ``a``/``d`` tilt by -/+ one step, ``s``
levels the wrist, ``g`` toggles the grip, ``q`` quits. Keys are taken one per control tick
from stdin, raw from a terminal and as plain characters from a pipe (so a script of keys is
a trajectory at the stream rate, and tests need no TTY); end of input quits.

Recording. The recorder runs the MuJoCo C twin (``RegraspSim``) in real time at its control
period and waits, before each episode, for a fresh glove target near level (within
``neutral_rad``), so an episode never starts with a jump. Each tick it turns the newest glove
target g into the MDP's action, the one whose wrist target lands closest to g::

  a = 1 if g - w > step / 2,  2 if g - w < -step / 2,  else 0      (w: the twin's wrist target)

and steps the twin with it (a stale or missing glove target is 0, hold). The wrist target so
follows the glove at most 0.01 rad per tick, and every recorded action is exactly what moved
it: replaying the actions from the same reset reproduces the episode. The twin grips by
itself within 10 mm of the goal (the paper's MDP); the glove's grip field is ignored while
recording. Episodes end as the twin's do (grip, drop or 150 steps); the file is checked with
``demos.validate`` before it is written. The recorder answers every glove packet's sender with
FEEDBACK (wrist angle, velocity, grip) so a glove application can show the hand's state.

Imports numpy, mujoco (the recorder's twin) and the standard library only.
"""

from __future__ import annotations

import collections
import csv
import math
import os
import pathlib
import select
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import IO, TYPE_CHECKING

import numpy as np

from regrasp_mjx import cmdline
from regrasp_mjx.deploy import link, protocol, run

if TYPE_CHECKING:  # the config pulls in the MuJoCo asset loader: only the recorder needs it
  from regrasp_mjx.config import EnvConfig

Source = Callable[[float], "tuple[float, float] | None"]
"""Glove source: seconds since the stream began -> (wrist target rad, grip 0..1), or None to end."""


# ---------------------------------------------------------------------------------------------
# Sources.


def sweep_source(amplitude_rad: float = 0.4, period_s: float = 4.0, cycles: float = 1.0) -> Source:
  """A triangle sweep 0 -> +A -> -A -> 0 per period, ``cycles`` times, grip open."""
  finite = math.isfinite(period_s) and math.isfinite(cycles)  # an infinite sweep never ends
  if not (0 < amplitude_rad <= protocol.WRIST_LIMIT_RAD and finite and period_s > 0 and cycles > 0):
    raise ValueError(
      f"need 0 < amplitude <= 0.88 and finite period, cycles > 0, got {amplitude_rad}, "
      f"{period_s}, {cycles}"
    )

  def source(t: float) -> tuple[float, float] | None:
    if t > cycles * period_s:
      return None
    phase = (t / period_s) % 1.0
    tri = 4 * phase if phase < 0.25 else (2 - 4 * phase if phase < 0.75 else 4 * phase - 4)
    return amplitude_rad * tri, 0.0

  return source


def csv_source(path: str | os.PathLike) -> Source:
  """Rows ``t_s, wrist_target_rad[, grip]`` (a header row is skipped), each held until the
  next; ends after the last row's time. Raises ValueError naming the file and row."""
  rows: list[tuple[float, float, float]] = []
  try:
    with open(path, newline="") as f:
      lines = list(csv.reader(f))
  except (UnicodeDecodeError, csv.Error) as e:
    raise ValueError(f"{path}: not a text CSV file ({e})") from e
  for i, row in enumerate(lines):
    if not row or row[0].strip().startswith("#"):
      continue
    try:
      vals = [float(v) for v in row]
    except ValueError:
      if i == 0:
        continue  # header
      raise ValueError(f"{path}: row {i + 1} is not numbers: {row}") from None
    if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals):
      raise ValueError(f"{path}: row {i + 1} must be 2 or 3 finite numbers, got {row}")
    if rows and vals[0] < rows[-1][0]:
      raise ValueError(f"{path}: row {i + 1}: times must not decrease")
    rows.append((vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0))
  if not rows:
    raise ValueError(f"{path}: no rows")
  times = np.array([r[0] for r in rows])

  def source(t: float) -> tuple[float, float] | None:
    if t > times[-1]:
      return None
    i = max(int(np.searchsorted(times, t, side="right")) - 1, 0)
    return rows[i][1], rows[i][2]

  return source


class KeyboardSource:
  """Keys from ``stream`` (stdin), one per call; a Source. See the module docstring."""

  def __init__(self, stream: IO[str] | None = None, step_rad: float = 0.01):
    # A NaN step would make every target NaN, each refused by stream_glove without a word.
    if not (math.isfinite(step_rad) and 0 < step_rad <= protocol.WRIST_LIMIT_RAD):
      raise ValueError(
        f"step_rad must be finite and in (0, {protocol.WRIST_LIMIT_RAD}] rad, got {step_rad}"
      )
    self.stream = stream if stream is not None else sys.stdin
    self.step_rad = step_rad
    self.target, self.grip = 0.0, 0.0
    self._keys: collections.deque[str] = collections.deque()
    self._eof = threading.Event()
    self._lock = threading.Lock()
    self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
    self._saved = None
    if self._tty:  # pragma: no cover - needs a terminal
      import termios
      import tty

      fd = self.stream.fileno()
      self._saved = termios.tcgetattr(fd)
      tty.setcbreak(fd)
    self._thread = threading.Thread(target=self._read, name="keyboard", daemon=True)
    self._thread.start()

  def _read(self) -> None:
    while True:
      ch = self.stream.read(1)
      if not ch:
        self._eof.set()
        return
      if ch in "adsgq":
        with self._lock:
          self._keys.append(ch)

  def __call__(self, t: float) -> tuple[float, float] | None:
    # The reader sets EOF after queueing every key: seen before the pop, an empty queue is the end.
    eof = self._eof.is_set()
    with self._lock:
      key = self._keys.popleft() if self._keys else None
    if key == "q" or (key is None and eof):
      return None
    lim, step = protocol.WRIST_LIMIT_RAD, self.step_rad
    if key in ("a", "d"):
      self.target = float(np.clip(self.target + (step if key == "d" else -step), -lim, lim))
    elif key == "s":
      self.target = 0.0
    elif key == "g":
      self.grip = 0.0 if self.grip else 1.0
    return self.target, self.grip

  def close(self) -> None:
    if self._saved is not None:  # pragma: no cover - needs a terminal
      import termios

      termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._saved)
      self._saved = None


def stream_glove(
  endpoint: link.UdpEndpoint,
  source: Source,
  *,
  rate_hz: float = 50.0,
  duration_s: float | None = None,
  clock: run.ScaledClock | None = None,
) -> dict[str, int]:
  """Sends the source's targets as GLOVE messages at ``rate_hz`` until it ends (or
  ``duration_s``); non-finite targets are never sent (counted ``refused``), finite ones are
  clipped to the protocol's ranges. Returns counts: sent, refused, feedback."""
  clock = clock or run.ScaledClock(1.0)
  if not (math.isfinite(rate_hz) and rate_hz > 0):  # an infinite rate sends without pause
    raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz}")
  counts = {"sent": 0, "refused": 0, "feedback": 0}
  t0 = clock()
  n = 0
  lim = protocol.WRIST_LIMIT_RAD
  while True:
    t = clock() - t0
    if duration_s is not None and t > duration_s:
      break
    out = source(t)
    if out is None:
      break
    target, grip = (float(v) for v in out)
    if math.isfinite(target) and math.isfinite(grip):
      body = protocol.Glove(min(max(target, -lim), lim), min(max(grip, 0.0), 1.0))
      counts["sent"] += endpoint.send(body)
    else:
      counts["refused"] += 1
    n += 1
    counts["feedback"] += len(endpoint.recv(0.0))
    clock.sleep(t0 + n / rate_hz - clock())
  return counts


# ---------------------------------------------------------------------------------------------
# The recorder.


def quantize_action(glove_rad: float, wrist_target_rad: float, step_rad: float = 0.01) -> int:
  """The MDP action whose wrist target lands closest to the glove's (ties: hold)."""
  d = glove_rad - wrist_target_rad
  if d > step_rad / 2:
    return 1
  if d < -step_rad / 2:
    return 2
  return 0


class Recorder:
  """Drives ``RegraspSim`` with streamed GLOVE targets and records episodes (module docstring).

  While ``record`` runs, ``sim`` (the twin), ``goal_mm`` and ``recording`` show the current
  episode, which is what an operator watches.
  """

  def __init__(
    self,
    cfg: EnvConfig | None = None,
    *,
    bind: link.Address = (link.LOOPBACK, 0),
    seed: int = 0,
    clock: run.ScaledClock | None = None,
    neutral_rad: float = 0.03,
    glove_timeout_s: float = 0.1,
    clock_offset_s: float | None = 0.0,
  ):
    from regrasp_mjx.config import EnvConfig
    from regrasp_mjx.sim import RegraspSim

    self.cfg = cfg = cfg or EnvConfig()
    self.clock = clock or run.ScaledClock(1.0)
    self.sim = RegraspSim(cfg, seed)
    self.rng = np.random.default_rng(seed)
    self.neutral_rad, self.glove_timeout_s = neutral_rad, glove_timeout_s
    receiver = protocol.Receiver(
      glove_timeout_s,
      types=[protocol.MsgType.GLOVE],
      clock_offset_s=clock_offset_s,  # None: estimated, for a glove on another host's clock
      clock=self.clock,
    )
    self.link = link.UdpEndpoint(bind, receiver=receiver, clock=self.clock)
    self.recording = False
    self.goal_mm = math.nan
    self.counts = {"ticks": 0, "episodes": 0, "kept": 0, "stale_ticks": 0}
    self._glove: tuple[float, float] | None = None  # (target, time)

  @property
  def address(self) -> link.Address:
    return self.link.address

  def record(
    self,
    episodes: int,
    *,
    timeout_s: float = 600.0,
    only_success: bool = False,
    on_episode: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
  ) -> list[dict]:
    """Records until ``episodes`` are kept (or ``timeout_s``, or ``stop``); returns them as
    ``demos.from_episodes`` takes them."""
    if episodes < 1:
      raise ValueError(f"episodes must be >= 1, got {episodes}")
    cfg, sim, clock = self.cfg, self.sim, self.clock
    kept: list[dict] = []
    ep: dict | None = None
    obs = None
    t0 = clock()
    t_next = t0
    while len(kept) < episodes and clock() - t0 < timeout_s:
      if stop is not None and stop.is_set():
        break
      now = clock()
      for msg in self.link.recv(0.0):
        self._glove = (msg.body.wrist_target_rad, now)
      fresh = self._glove is not None and now - self._glove[1] <= self.glove_timeout_s
      self.counts["ticks"] += 1
      if ep is None:
        if fresh and abs(self._glove[0]) <= self.neutral_rad:
          i = self.counts["episodes"]
          mag = self.rng.uniform(cfg.goal_min_mm, cfg.goal_max_mm)
          obs = sim.reset(goal_mm=mag if i % 2 else -mag)
          self.goal_mm = sim.goal_mm
          ep = {"obs": [], "actions": [], "rewards": []}
          self.recording = True
      else:
        if fresh:
          a = quantize_action(self._glove[0], sim.wrist_target, cfg.wrist_step_rad)
        else:
          a = 0
          self.counts["stale_ticks"] += 1
        r = sim.step(a)
        ep["obs"].append(obs)
        ep["actions"].append(a)
        ep["rewards"].append(r.reward)
        obs = r.obs
        if r.done:
          ep.update(
            object=cfg.object,
            friction=sim.friction,
            mass_g=sim.mass_g,
            goal_mm=sim.goal_mm,
            success=bool(r.success),
          )
          self.counts["episodes"] += 1
          if r.success or not only_success:
            kept.append(ep)
            self.counts["kept"] += 1
          if on_episode is not None:
            on_episode(ep)
          ep, self.recording = None, False
      if self.link.peer is not None:
        self.link.send(
          protocol.Feedback(
            float(np.clip(sim.wrist_rad, -math.pi, math.pi)),
            float(np.clip(sim.d.qvel[sim.ids.wrist_dof], -50.0, 50.0)),
            1.0 if sim.gripped else 0.0,
          )
        )
      t_next += cfg.ctrl_dt
      if clock() - t_next > 5 * cfg.ctrl_dt:  # far behind: skip ticks rather than burst them
        t_next = clock()
      # Glove packets arrive faster than ticks: take them while waiting, tick on time.
      while (rest := t_next - clock()) > 0:
        if select.select([self.link.socket], [], [], clock.wall(rest))[0]:
          for msg in self.link.recv(0.0):
            self._glove = (msg.body.wrist_target_rad, clock())
    return kept

  def close(self) -> None:
    self.link.close()

  def __enter__(self) -> Recorder:
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def save_demos(path: str | os.PathLike, episodes: list[dict], cfg: EnvConfig) -> pathlib.Path:
  """Builds, validates (``demos.validate``) and writes the recorded episodes."""
  from regrasp_mjx import demos

  d = demos.from_episodes(
    episodes, cfg, source="teleoperation (regrasp_mjx.deploy.teleop): GLOVE over UDP, MuJoCo C twin"
  )
  demos.validate(d.to_arrays(), f"demonstrations {path}")
  return demos.save(path, d)


# ---------------------------------------------------------------------------------------------
# CLI.


def _open_source(spec: str, args) -> Source:
  if spec == "sweep":
    return sweep_source(args.amplitude_rad, args.period_s, args.cycles)
  if spec.startswith("csv:"):
    return csv_source(spec[4:])
  raise ValueError(f"unknown source {spec!r}: expected sweep or csv:PATH")


def main(argv: Sequence[str] | None = None) -> int:
  p = cmdline.Parser(prog="python -m regrasp_mjx.deploy.teleop", description=__doc__.split("\n")[0])
  sub = p.add_subparsers(dest="cmd", required=True)
  g = sub.add_parser("glove", help="stream GLOVE wrist targets from a source")
  g.add_argument("--robot", required=True, help="HOST:PORT of a recorder or simrobot")
  g.add_argument("--source", default="sweep", help="sweep or csv:PATH")
  g.add_argument("--amplitude-rad", type=float, default=0.4)
  g.add_argument("--period-s", type=float, default=4.0)
  g.add_argument("--cycles", type=float, default=1.0)
  k = sub.add_parser(
    "keyboard", help="stream GLOVE targets from keys: a/d tilt, s level, g grip, q quit"
  )
  k.add_argument("--robot", required=True)
  k.add_argument("--step-rad", type=float, default=0.01)
  for q in (g, k):
    q.add_argument("--rate-hz", type=float, default=50.0)
    q.add_argument("--duration-s", type=float, default=None)
  r = sub.add_parser("record", help="record demonstrations from a glove stream")
  r.add_argument("--out", required=True, type=pathlib.Path)
  r.add_argument("--episodes", type=int, default=6)
  r.add_argument("--host", default=link.LOOPBACK)
  r.add_argument("--port", type=int, default=0, help="listen port (0: any free one)")
  r.add_argument("--object", default="cuboid")
  r.add_argument("--seed", type=int, default=0)
  r.add_argument("--timeout-s", type=float, default=600.0)
  r.add_argument("--only-success", action="store_true", help="keep successful episodes only")
  r.add_argument("--obs-velocities", action="store_true", help="record the 6-D observation")
  r.add_argument(
    "--clock-offset-s",
    type=run.clock_offset_arg,
    default=0.0,
    help="recorder minus glove clock, s: 0 on one host (default), 'auto' to estimate it (a "
    "glove on another machine, whose clock would make every packet stale or from the future)",
  )
  for q in (g, k, r):
    q.add_argument("--realtime-factor", type=float, default=1.0)
  args = p.parse_args(argv)
  try:
    clock = run.ScaledClock(args.realtime_factor)
    _check_flags(args)
    if args.cmd == "record":
      from regrasp_mjx.config import EnvConfig

      cmdline.check_output(args.out, "--out", "a demonstrations .npz")

      cfg = EnvConfig(object=args.object, obs_velocities=args.obs_velocities)
      host = run.host_arg(args.host)
      try:
        rec = Recorder(
          cfg,
          bind=(host, args.port),
          seed=args.seed,
          clock=clock,
          clock_offset_s=args.clock_offset_s,
        )
      except OSError as e:  # EADDRNOTAVAIL (not this host's address), EADDRINUSE (a taken port)
        raise ValueError(
          f"--host {args.host} --port {args.port}: cannot bind ({run.os_reason(e)})"
        ) from None
      with rec:
        host, port = rec.address
        print(f"teleop record: listening {host}:{port}", flush=True)

        def report(ep: dict) -> None:
          print(
            f"episode {rec.counts['episodes']}: goal {ep['goal_mm']:+.1f} mm, "
            f"{len(ep['actions'])} steps, {'success' if ep['success'] else 'fail'}",
            flush=True,
          )

        # Ctrl-C ends the recording, not the process: the episodes kept so far are saved.
        stop = threading.Event()
        previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
        try:
          eps = rec.record(
            args.episodes,
            timeout_s=args.timeout_s,
            only_success=args.only_success,
            on_episode=report,
            stop=stop,
          )
        finally:
          signal.signal(signal.SIGINT, previous)
      if stop.is_set():
        print(f"interrupted: {len(eps)} of {args.episodes} episodes kept", flush=True)
      if not eps:
        raise ValueError("no episodes recorded (is a glove streaming to the port?)")
      save_demos(args.out, eps, cfg)
      print(f"wrote {args.out}: {len(eps)} episodes, {sum(len(e['actions']) for e in eps)} steps")
      return 0
    robot = run.address_arg(args.robot, "--robot")
    source = KeyboardSource(step_rad=args.step_rad) if args.cmd == "keyboard" else None
    src = source if source is not None else _open_source(args.source, args)
    try:
      bind = run.bind_address(robot, None, f"--robot {args.robot}")
      with link.UdpEndpoint(bind, peer=robot, clock=clock) as ep:
        counts = stream_glove(
          ep, src, rate_hz=args.rate_hz, duration_s=args.duration_s, clock=clock
        )
    finally:
      if source is not None:
        source.close()
    print(
      f"teleop {args.cmd}: sent {counts['sent']}, refused {counts['refused']}, feedback {counts['feedback']}"
    )
    return 0
  except (ValueError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2


def _check_flags(args) -> None:
  """Raises ValueError naming the first flag of the subcommand whose value cannot work."""
  if args.cmd == "record":
    if not 0 <= args.port < 65536:
      raise ValueError(f"--port must be in [0, 65535], got {args.port}")
    if args.episodes < 1:
      raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if not (math.isfinite(args.timeout_s) and args.timeout_s > 0):
      raise ValueError(f"--timeout-s must be finite and > 0, got {args.timeout_s}")
    return
  if not (math.isfinite(args.rate_hz) and args.rate_hz > 0):
    raise ValueError(f"--rate-hz must be finite and > 0, got {args.rate_hz}")
  d = args.duration_s
  if d is not None and not (math.isfinite(d) and d >= 0):
    raise ValueError(f"--duration-s must be finite and >= 0 (leave it out: no limit), got {d}")
  if args.cmd == "keyboard":
    lim = protocol.WRIST_LIMIT_RAD
    if not (math.isfinite(args.step_rad) and 0 < args.step_rad <= lim):
      raise ValueError(f"--step-rad must be finite and in (0, {lim}] rad, got {args.step_rad}")


if __name__ == "__main__":
  sys.exit(main())
