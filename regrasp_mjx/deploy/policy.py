"""The exported policy file (``.npz``, format 1) and its numpy runtime.

A trained policy leaves the JAX world as one ``.npz`` that a robot's CPU can run with numpy
alone. The file holds, and nothing else:

- ``format_version``: int64 scalar, 1.
- ``metadata``: uint8 array of UTF-8 JSON (``regrasp_mjx.io.json_to_array``) with ``format``
  (``"regrasp_mjx.policy"``), ``format_version``, ``obs_names``, ``obs_units``, ``actions``,
  ``ctrl_dt_s``, ``wrist_step_rad``, ``activation`` (``"relu"``), ``algo``, ``config`` and
  ``source_version``.
- ``obs_mean``, ``obs_std`` float32 ``[obs_dim]`` (std > 0) and ``obs_clip`` float32 scalar:
  ``x = (obs - obs_mean) / obs_std``, then clipped to ``+-obs_clip`` when ``obs_clip > 0``.
- ``policy/w0 [obs_dim, h0]``, ``policy/b0 [h0]``, ..., ``policy/wN [h_{N-1}, n_actions]``,
  ``policy/bN [n_actions]`` float32: ReLU after every layer but the last, whose outputs are the
  logits of a categorical distribution over ``actions``.

The file is read with ``allow_pickle=False``, so a crafted file can never run code; every
array is checked (names, dtypes, shapes that chain, finiteness) before a policy is built.
"""

from __future__ import annotations

import math
import os
import pathlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from regrasp_mjx import __version__
from regrasp_mjx.io import FileFormatError, array_to_json, atomic_save_npz, json_to_array, load_npz

FORMAT = "regrasp_mjx.policy"
FORMAT_VERSION = 1
ACTIVATION = "relu"

REQUIRED_METADATA: dict[str, type | tuple[type, ...]] = {
  "format": str,
  "format_version": int,
  "obs_names": list,
  "obs_units": list,
  "actions": list,
  "ctrl_dt_s": (int, float),
  "wrist_step_rad": (int, float),
  "activation": str,
  "algo": str,
  "config": dict,
  "source_version": str,
}
"""Metadata keys every policy file carries, with the JSON type of each."""

_LAYER_RE = re.compile(r"^policy/([wb])(\d+)$")
_FIXED_KEYS = ("format_version", "metadata", "obs_mean", "obs_std", "obs_clip")


class PolicyFileError(FileFormatError):
  """A policy file (or the arrays about to be saved as one) is malformed; the message says how."""


def action_labels(wrist_step_rad: float) -> list[str]:
  """A policy file's ``actions`` for a wrist step: the paper's three, {0: hold, 1: +step,
  2: -step} on the wrist servo's target (1 raises the palm's +y end, so the object slides
  towards -y). The exporter writes them; eval.py and the controller run a file only if its
  actions are these."""
  return ["hold", f"+{wrist_step_rad} rad", f"-{wrist_step_rad} rad"]


def _check_metadata(meta: Any, obs_dim: int, n_actions: int, where: str) -> dict:
  if not isinstance(meta, dict):
    raise PolicyFileError(f"{where}: metadata must be a JSON object, got {type(meta).__name__}")
  missing = [k for k in REQUIRED_METADATA if k not in meta]
  if missing:
    raise PolicyFileError(f"{where}: metadata lacks {', '.join(missing)}")
  for k, t in REQUIRED_METADATA.items():
    # bool is an int subclass in Python, but True is never a valid version or time step.
    if not isinstance(meta[k], t) or isinstance(meta[k], bool):
      raise PolicyFileError(
        f"{where}: metadata {k!r} must be {getattr(t, '__name__', 'a number')}, "
        f"got {type(meta[k]).__name__}"
      )
  if meta["format"] != FORMAT:
    raise PolicyFileError(f"{where}: metadata format is {meta['format']!r}, expected {FORMAT!r}")
  if meta["format_version"] != FORMAT_VERSION:
    raise PolicyFileError(
      f"{where}: unknown metadata format_version {meta['format_version']} "
      f"(this runtime reads {FORMAT_VERSION})"
    )
  if meta["activation"] != ACTIVATION:
    raise PolicyFileError(
      f"{where}: activation {meta['activation']!r} is not supported (only {ACTIVATION!r})"
    )
  for k, n in (("obs_names", obs_dim), ("obs_units", obs_dim), ("actions", n_actions)):
    v = meta[k]
    if len(v) != n or not all(isinstance(s, str) for s in v):
      raise PolicyFileError(f"{where}: metadata {k!r} must be {n} strings, got {v!r}")
  for k in ("ctrl_dt_s", "wrist_step_rad"):
    if not math.isfinite(meta[k]) or meta[k] <= 0:
      raise PolicyFileError(f"{where}: metadata {k!r} must be a positive number, got {meta[k]}")
  return meta


def _check_arrays(arrays: Mapping[str, np.ndarray], where: str) -> tuple:
  """Validates the arrays of a policy file; returns (layers, mean, std, clip)."""
  for k, a in arrays.items():
    if a.dtype == object:
      raise PolicyFileError(f"{where}: array {k!r} has dtype object (pickle), refused")
  missing = [k for k in _FIXED_KEYS if k not in arrays]
  if missing:
    raise PolicyFileError(f"{where}: missing array(s) {', '.join(missing)}")
  ws: dict[int, np.ndarray] = {}
  bs: dict[int, np.ndarray] = {}
  for k, a in arrays.items():
    if k in _FIXED_KEYS:
      continue
    m = _LAYER_RE.match(k)
    if m is None:
      raise PolicyFileError(f"{where}: unexpected array {k!r}")
    (ws if m.group(1) == "w" else bs)[int(m.group(2))] = a
  n_layers = len(ws)
  if n_layers == 0:
    raise PolicyFileError(f"{where}: missing array policy/w0 (no layers)")
  for i in range(n_layers):
    for name, d in (("w", ws), ("b", bs)):
      if i not in d:
        raise PolicyFileError(f"{where}: missing array policy/{name}{i}")
  extra = sorted((set(ws) | set(bs)) - set(range(n_layers)))
  if extra:
    raise PolicyFileError(f"{where}: layer indices {extra} do not follow 0..{n_layers - 1}")

  layer_names = [f"policy/{c}{i}" for i in range(n_layers) for c in "wb"]
  for name in ("obs_mean", "obs_std", "obs_clip", *layer_names):
    a = arrays[name]
    if a.dtype != np.float32:
      raise PolicyFileError(f"{where}: array {name!r} has dtype {a.dtype}, expected float32")
    if not np.all(np.isfinite(a)):
      raise PolicyFileError(f"{where}: array {name!r} has non-finite values")
  layers = []
  fan_in = None
  for i in range(n_layers):
    w, b = ws[i], bs[i]
    if w.ndim != 2:
      raise PolicyFileError(f"{where}: policy/w{i} must be 2-D [in, out], got shape {w.shape}")
    if b.shape != (w.shape[1],):
      raise PolicyFileError(
        f"{where}: policy/b{i} has shape {b.shape}, expected ({w.shape[1]},) to match policy/w{i}"
      )
    if fan_in is not None and w.shape[0] != fan_in:
      raise PolicyFileError(
        f"{where}: layers do not chain: policy/w{i} has {w.shape[0]} inputs but "
        f"policy/w{i - 1} has {fan_in} outputs"
      )
    if w.shape[0] == 0 or w.shape[1] == 0:
      raise PolicyFileError(f"{where}: policy/w{i} has an empty dimension {w.shape}")
    fan_in = w.shape[1]
    layers.append((w, b))
  obs_dim = layers[0][0].shape[0]
  mean, std, clip = arrays["obs_mean"], arrays["obs_std"], arrays["obs_clip"]
  for name, a in (("obs_mean", mean), ("obs_std", std)):
    if a.shape != (obs_dim,):
      raise PolicyFileError(
        f"{where}: {name} has shape {a.shape}, expected ({obs_dim},) to match policy/w0"
      )
  if not np.all(std > 0):
    raise PolicyFileError(f"{where}: obs_std must be > 0, got {std.tolist()}")
  if clip.shape != ():
    raise PolicyFileError(f"{where}: obs_clip must be a scalar, got shape {clip.shape}")
  if clip < 0:
    raise PolicyFileError(f"{where}: obs_clip must be >= 0 (0 = no clipping), got {float(clip)}")
  return layers, mean, std, clip


def _check_version(a: np.ndarray, where: str) -> None:
  if a.shape != () or a.dtype.kind not in "iu":
    raise PolicyFileError(
      f"{where}: format_version must be an integer scalar, got {a.dtype} {a.shape}"
    )
  if int(a) != FORMAT_VERSION:
    raise PolicyFileError(
      f"{where}: unknown format_version {int(a)} (this runtime reads {FORMAT_VERSION})"
    )


class NumpyPolicy:
  """Runs an exported policy with numpy: normalization, an MLP with ReLU, softmax.

  ``logits``, ``probs`` and ``act`` take one observation ``[obs_dim]`` or a batch
  ``[B, obs_dim]`` and return ``[n_actions]`` / ``[B, n_actions]`` float64 (``act``: an int, or
  int64 ``[B]``). Weights are held in float64; a single observation and the same observation
  inside a batch agree to rounding (about 1e-16 relative: the two paths use different BLAS
  kernels). The single-observation path reuses preallocated
  buffers (a control loop calls it every step), so one instance must not be shared between
  threads.
  """

  def __init__(
    self,
    layers: Sequence[tuple[np.ndarray, np.ndarray]],
    obs_mean: np.ndarray,
    obs_std: np.ndarray,
    obs_clip: float,
    metadata: Mapping[str, Any],
  ):
    self._w = [np.ascontiguousarray(w, dtype=np.float64) for w, _ in layers]
    self._b = [np.ascontiguousarray(b, dtype=np.float64) for _, b in layers]
    self._mean = np.asarray(obs_mean, dtype=np.float64).copy()
    self._inv_std = 1.0 / np.asarray(obs_std, dtype=np.float64)
    self._clip = float(obs_clip)
    self.metadata: dict = dict(metadata)
    self.obs_dim: int = self._w[0].shape[0]
    self.n_actions: int = self._w[-1].shape[1]
    # Buffers of the single-observation path: one per layer output, plus the normalized input.
    self._x = np.empty(self.obs_dim)
    self._h = [np.empty(w.shape[1]) for w in self._w]
    self._hidden = list(zip(self._w[:-1], self._b[:-1], self._h[:-1], strict=True))

  @property
  def actions(self) -> list[str]:
    """Action names, index-aligned with the logits."""
    return list(self.metadata["actions"])

  def _check_obs(self, obs: ArrayLike) -> np.ndarray:
    x = np.asarray(obs, dtype=np.float64)
    if x.ndim not in (1, 2) or x.shape[-1] != self.obs_dim:
      raise ValueError(
        f"observation has shape {x.shape}; expected ({self.obs_dim},) or (B, {self.obs_dim}) "
        f"for {self.metadata.get('obs_names')}"
      )
    # A sum is finite only if every element is, and costs one pass (a control loop calls this
    # every step); it also overflows for finite values near 1e308, so a non-finite sum is only
    # a hint, settled element by element.
    if not math.isfinite(x.sum()):
      bad = np.argwhere(~np.isfinite(x))
      if len(bad):
        where = bad[0].tolist()
        raise ValueError(f"observation has a non-finite value at index {where}: {x[tuple(where)]}")
    return x

  def _forward1(self, x: np.ndarray) -> np.ndarray:
    """Logits of one checked observation, in the preallocated buffers (overwritten next call)."""
    z = self._x
    np.subtract(x, self._mean, out=z)
    np.multiply(z, self._inv_std, out=z)
    if self._clip > 0:
      np.clip(z, -self._clip, self._clip, out=z)
    for w, b, h in self._hidden:
      np.dot(z, w, out=h)
      h += b
      np.maximum(h, 0.0, out=h)
      z = h
    out = self._h[-1]
    np.dot(z, self._w[-1], out=out)
    out += self._b[-1]
    return out

  def _forward_batch(self, x: np.ndarray) -> np.ndarray:
    z = (x - self._mean) * self._inv_std
    if self._clip > 0:
      z = np.clip(z, -self._clip, self._clip)
    for w, b in zip(self._w[:-1], self._b[:-1], strict=True):
      z = np.maximum(z @ w + b, 0.0)
    return z @ self._w[-1] + self._b[-1]

  def logits(self, obs: ArrayLike) -> np.ndarray:
    """Logits ``[n_actions]`` or ``[B, n_actions]`` (float64)."""
    x = self._check_obs(obs)
    if x.ndim == 1:
      return self._forward1(x).copy()
    return self._forward_batch(x)

  def probs(self, obs: ArrayLike) -> np.ndarray:
    """Action probabilities (softmax of the logits, max-subtracted so it cannot overflow)."""
    z = self.logits(obs)
    z -= z.max(axis=-1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=-1, keepdims=True)
    return z

  def act(self, obs: ArrayLike) -> int | np.ndarray:
    """Greedy action: an ``int`` for one observation, int64 ``[B]`` for a batch."""
    x = self._check_obs(obs)
    if x.ndim == 1:
      return int(self._forward1(x).argmax())
    return self._forward_batch(x).argmax(axis=-1)


def save_policy(
  path: str | os.PathLike,
  layers: Sequence[tuple[np.ndarray, np.ndarray]],
  obs_mean: np.ndarray,
  obs_std: np.ndarray,
  obs_clip: float,
  metadata: Mapping[str, Any],
) -> pathlib.Path:
  """Validates and writes a policy file atomically; returns its path.

  ``layers`` is ``[(w0 [obs_dim, h0], b0 [h0]), ..., (wN, bN [n_actions])]``; arrays are stored
  as float32. ``metadata`` needs ``obs_names``, ``obs_units``, ``actions``, ``ctrl_dt_s``,
  ``wrist_step_rad``, ``algo`` and ``config``; ``format``, ``format_version`` and ``activation``
  are filled in, and ``source_version`` defaults to this package's version.
  """
  where = f"policy {path}"
  meta = dict(metadata)
  meta.setdefault("format", FORMAT)
  meta.setdefault("format_version", FORMAT_VERSION)
  meta.setdefault("activation", ACTIVATION)
  meta.setdefault("source_version", __version__)
  if len(layers) == 0:
    raise PolicyFileError(f"{where}: no layers given")
  # Overflow to inf in the float32 cast is reported as non-finite below, not as a warning.
  with np.errstate(over="ignore"):
    arrays: dict[str, np.ndarray] = {
      "format_version": np.asarray(FORMAT_VERSION, dtype=np.int64),
      "obs_mean": np.asarray(obs_mean, dtype=np.float32),
      "obs_std": np.asarray(obs_std, dtype=np.float32),
      "obs_clip": np.asarray(obs_clip, dtype=np.float32),
    }
    for i, layer in enumerate(layers):
      if len(layer) != 2:
        raise PolicyFileError(f"{where}: layer {i} must be a (w, b) pair")
      arrays[f"policy/w{i}"] = np.asarray(layer[0], dtype=np.float32)
      arrays[f"policy/b{i}"] = np.asarray(layer[1], dtype=np.float32)
  try:
    arrays["metadata"] = json_to_array(meta)
  except (TypeError, ValueError) as e:
    raise PolicyFileError(f"{where}: metadata is not JSON-serialisable ({e})") from e
  checked, *_ = _check_arrays(arrays, where)
  _check_metadata(meta, checked[0][0].shape[0], checked[-1][0].shape[1], where)
  return atomic_save_npz(path, arrays)


def load_policy(path: str | os.PathLike) -> NumpyPolicy:
  """Loads and validates a policy file; raises PolicyFileError naming the file and the problem."""
  where = f"policy {path}"
  try:
    arrays = load_npz(path, what="policy")
  except PolicyFileError:
    raise
  except FileFormatError as e:
    raise PolicyFileError(str(e)) from e
  if "format_version" not in arrays:
    raise PolicyFileError(f"{where}: missing array format_version (not a policy file?)")
  _check_version(arrays["format_version"], where)
  layers, mean, std, clip = _check_arrays(arrays, where)
  try:
    meta = array_to_json(arrays["metadata"], what=f"{where}: metadata")
  except FileFormatError as e:
    raise PolicyFileError(str(e)) from e
  meta = _check_metadata(meta, layers[0][0].shape[0], layers[-1][0].shape[1], where)
  return NumpyPolicy(layers, mean, std, float(clip), meta)
