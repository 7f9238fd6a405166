"""Command-line overrides (``--section.field=value``) and the config's JSON round trip."""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any

from dlom_jax.config.schema import Config, ConfigError

def _coerce(text: str, annotation: Any, where: str) -> Any:
  """Parses ``text`` into the type named by a dataclass field annotation."""
  origin = typing.get_origin(annotation)
  if origin is tuple:
    args = typing.get_args(annotation)
    body = text.strip("()[] ")
    items = [t.strip() for t in body.split(",")] if body else []
    if "" in items:  # "a,,b" or a trailing comma: a value left out, not one to skip
      raise ConfigError(f"{where}={text!r}: an empty item in the comma-separated list")
    elem = args[0]
    if len(args) != 2 or args[1] is not Ellipsis:
      if len(items) != len(args):
        raise ConfigError(f"{where}={text!r}: expected {len(args)} comma-separated values")
      return tuple(_coerce(t, a, where) for t, a in zip(items, args))
    return tuple(_coerce(t, elem, where) for t in items)
  try:
    if annotation is bool:
      if text.lower() in ("1", "true", "yes", "on"):
        return True
      if text.lower() in ("0", "false", "no", "off"):
        return False
      raise ValueError(text)
    if annotation is int:
      return int(text)
    if annotation is float:
      return float(text)
    if annotation is str:
      return text
  except ValueError:
    raise ConfigError(f"{where}={text!r}: not a valid {annotation.__name__}") from None
  raise ConfigError(f"{where}: cannot override a field of type {annotation}")


def override(cfg: Any, dotted: str, text: str, _where: str = "") -> Any:
  """Returns a copy of ``cfg`` with the field at ``dotted`` (e.g. ``sim.n_capsules``) set."""
  where = _where or dotted
  head, _, rest = dotted.partition(".")
  hints = typing.get_type_hints(type(cfg))
  names = {f.name for f in dataclasses.fields(cfg)}
  if head not in names:
    raise ConfigError(f"{where}: unknown field {head!r} of {type(cfg).__name__}; "
                      f"known: {sorted(names)}")
  current = getattr(cfg, head)
  if rest:
    if not dataclasses.is_dataclass(current):
      raise ConfigError(f"{where}: {head!r} has no sub-fields")
    return dataclasses.replace(cfg, **{head: override(current, rest, text, where)})
  if dataclasses.is_dataclass(current):
    raise ConfigError(f"{where}: is a section; set one of its fields")
  return dataclasses.replace(cfg, **{head: _coerce(text, hints[head], where)})


def apply_overrides(cfg: Config, args: list[str]) -> Config:
  """Applies ``--a.b=value`` (or ``--a.b value``) arguments; raises on anything unknown."""
  i = 0
  while i < len(args):
    arg = args[i]
    if not arg.startswith("--"):
      raise ConfigError(f"{arg!r}: overrides look like --section.field=value")
    key, eq, value = arg[2:].partition("=")
    if not eq:
      if i + 1 >= len(args):
        raise ConfigError(f"{arg}: missing a value")
      i += 1
      value = args[i]
    cfg = override(cfg, key, value)
    i += 1
  return cfg


def to_dict(cfg: Any) -> dict:
  return dataclasses.asdict(cfg)


def to_json(cfg: Any) -> str:
  return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


def as_saved(cfg: Any) -> dict:
  """A config (or section) in the JSON form files hold it: lists for tuples."""
  return json.loads(to_json(cfg))


def section_differences(saved: Any, current: Any, where: str,
                        fields: tuple[str, ...] | None = None) -> list[str]:
  """Where a config section as a file stored it (a dict) differs from ``current`` (a section
  dataclass) in ``fields`` (default: all): ``where.field: stored vs ours``, first field
  first. The stored one is read as today's section, so fields added since it was written
  hold their defaults; ConfigError if it does not read (a field unknown here)."""
  from dlom_jax.utils import differences

  stored, ours = as_saved(from_dict(type(current), saved)), as_saved(current)
  if fields is not None:
    stored, ours = ({k: d[k] for k in fields} for d in (stored, ours))
  return differences(stored, ours, where)


def from_dict(cls: type, data: dict) -> Any:
  """Rebuilds a (nested) config dataclass from ``to_dict`` output.

  A key the dataclass does not have raises ConfigError naming it (a file from another
  version, or a typo): nothing is dropped silently. A missing key takes the field's
  default, so files written before a field was added still load.
  """
  if not isinstance(data, dict):
    raise ConfigError(f"{cls.__name__}: expected a dict of fields, got {type(data).__name__}")
  hints = typing.get_type_hints(cls)
  names = {f.name for f in dataclasses.fields(cls)}
  unknown = sorted(set(data) - names)
  if unknown:
    raise ConfigError(f"{cls.__name__}: unknown field(s) {unknown}; known: {sorted(names)}")
  kwargs = {}
  for f in dataclasses.fields(cls):
    if f.name not in data:
      continue
    value, hint = data[f.name], hints[f.name]
    if dataclasses.is_dataclass(hint):
      try:
        value = from_dict(hint, value)
      except ConfigError as e:
        raise ConfigError(f"{f.name}.{e}") from None
    elif typing.get_origin(hint) is tuple:
      value = tuple(value)
    kwargs[f.name] = value
  return cls(**kwargs)
