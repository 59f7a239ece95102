"""A config field's meaning and allowed values, declared with the field.

`knob(default, meaning, allowed)` is a dataclass field whose metadata holds what the field means
(experiments.run's --help) and the values it takes on its own (`Allowed`: config.validate's
checks). Checks between fields (t_online divides online_steps, ...) are config.validate's, and
run only on fields whose own values passed, so no check assumes another one held.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Mapping, Optional


@dataclasses.dataclass(frozen=True)
class Allowed:
  """The values a field takes on its own: those where `test(value)` holds, in words `text`."""
  test: Callable[[Any], bool]
  text: str


def at_least(low, note: str = "") -> Allowed:
  return Allowed(lambda v: v >= low, f">= {low}{note}")


def above(low) -> Allowed:
  return Allowed(lambda v: v > low, f"> {low}")


def below(high, what: str) -> Allowed:
  return Allowed(lambda v: v < high, f"below {what} {high}")


def interval(low, high, closed_low: bool, closed_high: bool) -> Allowed:
  """[low, high], (low, high], ... as `closed_*` say."""
  def test(v):
    return (v >= low if closed_low else v > low) and (v <= high if closed_high else v < high)
  return Allowed(test, f"in {'[(' [not closed_low]}{low}, {high}{'])' [not closed_high]}")


def one_of(*choices: str) -> Allowed:
  """'a or b', 'a, b or c'."""
  words = " or ".join(choices) if len(choices) < 3 else (
      f"{', '.join(choices[:-1])} or {choices[-1]}")
  return Allowed(lambda v: v in choices, words)


def widths() -> Allowed:
  """Layer widths: at least one, each >= 1 (none would make the networks linear)."""
  return Allowed(lambda v: len(v) >= 1 and all(x >= 1 for x in v),
                 "one or more widths, all >= 1 (e.g. 256,256)")


# The device's counters, buffer sizes and row indices are int32: no integer knob exceeds this.
INT32_MAX = 2**31 - 1


def _above_int32(value) -> bool:
  """Whether an integer value (or a tuple of them) exceeds INT32_MAX."""
  values = value if isinstance(value, (tuple, list)) else (value,)
  return any(isinstance(v, int) and not isinstance(v, bool) and v > INT32_MAX for v in values)


def knob(default, meaning: str, allowed: Optional[Allowed] = None):
  """A dataclass field with its meaning (--help) and its own allowed values."""
  return dataclasses.field(default=default, metadata={"help": meaning, "allowed": allowed})


def field_help(field: dataclasses.Field) -> str:
  """'meaning; allowed values' of a field declared with `knob` ('' for another field)."""
  text, allowed = field.metadata.get("help", ""), field.metadata.get("allowed")
  return f"{text}; {allowed.text}" if allowed and text else text


def show(value) -> str:
  """A value as error messages write it: 'float32' quoted, (64, 64) as [64, 64]."""
  if isinstance(value, str):
    return repr(value)
  return str(list(value)) if isinstance(value, (tuple, list)) else str(value)


def value_errors(values: Mapping[str, tuple[Any, Optional[Allowed]]]) -> dict[str, str]:
  """{name: error} of the values (name: (value, Allowed or None)) that are non-finite floats,
  integers above INT32_MAX or outside their allowed values; each value is judged alone."""
  errors = {}
  for name, (value, allowed) in values.items():
    if isinstance(value, float) and not math.isfinite(value):
      errors[name] = f"{name}={value} must be finite"
    elif _above_int32(value):
      errors[name] = (f"{name}={show(value)} must be <= {INT32_MAX} (the device's counters and "
                      "buffer indices are int32)")
    elif allowed is not None and not allowed.test(value):
      errors[name] = f"{name}={show(value)} must be {allowed.text}"
  return errors
