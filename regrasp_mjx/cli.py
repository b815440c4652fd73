"""Command-line flags generated from the typed configs: every field is a documented flag.

``--<section>.<field>`` (for example ``--ppo.learning-rate 3e-4``) for each field of the env,
net, ppo, gail and bc sections and of TrainConfig itself; the help text is the docstring written
under the field in ``config.py``. Only flags given on the command line override the preset.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import types
import typing

from regrasp_mjx import config as config_lib

SECTIONS = {
  "env": config_lib.EnvConfig,
  "net": config_lib.NetConfig,
  "ppo": config_lib.PPOConfig,
  "gail": config_lib.GAILConfig,
  "bc": config_lib.BCConfig,
}


@functools.cache
def field_docs(cls) -> dict[str, str]:
  """The docstrings written under each field of a dataclass (parsed from its source)."""
  tree = ast.parse(inspect.getsource(cls))
  body = tree.body[0].body
  docs = {}
  for a, b in zip(body, body[1:], strict=False):
    if (
      isinstance(a, ast.AnnAssign)
      and isinstance(a.target, ast.Name)
      and isinstance(b, ast.Expr)
      and isinstance(b.value, ast.Constant)
      and isinstance(b.value.value, str)
    ):
      docs[a.target.id] = " ".join(b.value.value.split())
  return docs


def _kind(tp):
  """(argparse kwargs) for a field type."""
  origin = typing.get_origin(tp)
  args = typing.get_args(tp)
  if origin in (typing.Union, types.UnionType):
    inner = [a for a in args if a is not type(None)][0]
    return _kind(inner)
  if tp is bool:
    return {"action": argparse.BooleanOptionalAction}
  if origin is tuple:
    elem = args[0]
    n = "+" if (len(args) == 2 and args[1] is Ellipsis) else len(args)
    return {"type": elem, "nargs": n}
  return {"type": tp}


def show_value(v) -> str:
  if isinstance(v, tuple):
    return " ".join(show_value(x) for x in v)
  if isinstance(v, float):
    return f"{v:g}"
  return str(v) if v != "" else "''"


@functools.cache
def _preset(name: str, algo: str) -> config_lib.TrainConfig:
  return config_lib.PRESETS[name](algo=algo)


def preset_values(section: str, name: str) -> str:
  """What each preset sets a field to, for its help: ``(every preset: 0.95)``, or
  ``(cpu: 64, gpu: 4096, paper: 1)``, with an algorithm named where its preset differs
  (``gpu: 0.0003 (ppo: 0.0001)``)."""
  seen: dict[str, str] = {}
  for pname in config_lib.PRESETS:
    by_algo = {}
    for algo in config_lib.ALGOS:
      cfg = _preset(pname, algo)
      by_algo[algo] = show_value(getattr(cfg if section == "top" else getattr(cfg, section), name))
    base = by_algo[config_lib.ALGOS[0]]
    rest = [f"{a}: {v}" for a, v in by_algo.items() if v != base]
    seen[pname] = f"{base} ({', '.join(rest)})" if rest else base
  if len(set(seen.values())) == 1:
    return f"(every preset: {next(iter(seen.values()))})"
  return "(" + ", ".join(f"{k}: {v}" for k, v in seen.items()) + ")"


def add_config_flags(p: argparse.ArgumentParser, skip: set[str] = frozenset()) -> None:
  """A flag for each config field; its help ends with what each preset sets it to."""
  hints_top = typing.get_type_hints(config_lib.TrainConfig)
  g = p.add_argument_group("training (TrainConfig)")
  for f in dataclasses.fields(config_lib.TrainConfig):
    if f.name in SECTIONS or f.name in skip:
      continue
    g.add_argument(
      f"--{f.name.replace('_', '-')}",
      dest=f"top.{f.name}",
      default=None,
      help=f"{field_docs(config_lib.TrainConfig).get(f.name, '')} {preset_values('top', f.name)}",
      **_kind(hints_top[f.name]),
    )
  for sec, cls in SECTIONS.items():
    g = p.add_argument_group(f"{sec} ({cls.__name__})")
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
      g.add_argument(
        f"--{sec}.{f.name.replace('_', '-')}",
        dest=f"{sec}.{f.name}",
        default=None,
        help=f"{field_docs(cls).get(f.name, '')} {preset_values(sec, f.name)}",
        **_kind(hints[f.name]),
      )


def overrides(args: argparse.Namespace) -> dict[str, dict]:
  """Flags that were given, grouped by section ('top' for TrainConfig's own fields)."""
  out: dict[str, dict] = {}
  for k, v in vars(args).items():
    if v is None or "." not in k:
      continue
    sec, name = k.split(".", 1)
    out.setdefault(sec, {})[name] = tuple(v) if isinstance(v, list) else v
  return out


def apply(cfg: config_lib.TrainConfig, ov: dict[str, dict]) -> config_lib.TrainConfig:
  """A copy of cfg with the given overrides (validated by each dataclass)."""
  subs = {}
  for sec in SECTIONS:
    if sec in ov:
      try:
        subs[sec] = dataclasses.replace(getattr(cfg, sec), **ov[sec])
      except ValueError as e:
        raise ValueError(flag_error(sec, e)) from e
  return dataclasses.replace(cfg, **subs, **ov.get("top", {}))


def flag_error(section: str, e: ValueError) -> str:
  """A section's check message, led by its flag when it starts with a field's name
  ("learning_rate must be ..." under gail: "--gail.learning-rate: learning_rate must be ...")."""
  msg = str(e)
  name = msg.split(" ", 1)[0]
  fields = {f.name for f in dataclasses.fields(SECTIONS[section])}
  return f"--{section}.{name.replace('_', '-')}: {msg}" if name in fields else msg
