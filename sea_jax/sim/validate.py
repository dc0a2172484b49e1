"""The shared validators of every config's `__post_init__`: host-side checks of user input.

Every config dataclass in sea_jax (`sim.model.ArmConfig`, `envs.env.EnvConfig` and `RewardScales`,
`envs.randomization.DomainRandomization`, `control.dmp.DMPConfig`, the agents' configs) checks its
fields with these functions, once, at construction. Each raises `ValueError` with one message that
names the field, the bad value and what is allowed, e.g.

    learning_rate: got inf, must be a finite number > 0
    stiffness: got (inf, inf, inf), must be 3 finite numbers > 0
    num_envs: got True, must be an integer >= 1

Real numbers are always refused when NaN or +-inf (a NaN compares false with every bound, so a
check like `not x > 0` alone would let `-inf` through as `< 0` but with the wrong reason, and a
bound-free field would take anything); `bool` is never an integer or a number here, although
Python counts it as one.

Public API:
  `integer(name, value, low, high, optional)`: one integer.
  `real(name, value, low, high, low_open, high_open, optional)`: one finite real number.
  `reals(name, value, shape, low, high, low_open, high_open)`: an array of finite reals.
  `choice(name, value, allowed)`: one of a few values.
  `sizes(name, value, low)`: a tuple of integers, e.g. hidden layer widths.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Collection, Optional

import numpy as np


def _number_text(x: float) -> str:
  return f"{x:g}" if isinstance(x, float) else str(x)


def _bounds_text(low: Optional[float], high: Optional[float], low_open: bool,
                 high_open: bool) -> str:
  """' > 0', ' <= 1', ' in [0, 1)' or ''."""
  if low is None and high is None:
    return ""
  if high is None:
    return f" {'>' if low_open else '>='} {_number_text(low)}"
  if low is None:
    return f" {'<' if high_open else '<='} {_number_text(high)}"
  return (f" in {'(' if low_open else '['}{_number_text(low)}, "
          f"{_number_text(high)}{')' if high_open else ']'}")


def _is_integer(value: Any) -> bool:
  return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _is_real(value: Any) -> bool:
  return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _within(x: float, low: Optional[float], high: Optional[float], low_open: bool,
            high_open: bool) -> bool:
  if low is not None and not (x > low if low_open else x >= low):
    return False
  if high is not None and not (x < high if high_open else x <= high):
    return False
  return True


def integer(name: str, value: Any, low: Optional[int] = None, high: Optional[int] = None,
            optional: bool = False) -> None:
  """Checks that `value` is an integer in `[low, high]` (or None, where `optional`).

  Args:
    name: the field's name, the start of the message.
    value: the field's value; `bool` is refused, numpy integers are taken.
    low: smallest allowed value, or None.
    high: largest allowed value, or None.
    optional: None is allowed.

  Raises:
    ValueError: `name: got <value>, must be [None or ]an integer >= <low>`.
  """
  if optional and value is None:
    return
  if not _is_integer(value) or not _within(value, low, high, False, False):
    allowed = "None or an integer" if optional else "an integer"
    raise ValueError(f"{name}: got {value!r}, must be {allowed}"
                     f"{_bounds_text(low, high, False, False)}")


def real(name: str, value: Any, low: Optional[float] = None, high: Optional[float] = None,
         low_open: bool = False, high_open: bool = False, optional: bool = False) -> None:
  """Checks that `value` is a finite real number within the bounds (or None, where `optional`).

  NaN and +-inf are always refused, whatever the bounds.

  Args:
    name: the field's name, the start of the message.
    value: the field's value (int, float or numpy scalar; `bool` is refused).
    low: lower bound, or None.
    high: upper bound, or None.
    low_open: `value > low` instead of `>=`.
    high_open: `value < high` instead of `<=`.
    optional: None is allowed.

  Raises:
    ValueError: `name: got <value>, must be [None or ]a finite number > <low>` (or `in [a, b)`).
  """
  if optional and value is None:
    return
  if (not _is_real(value) or not math.isfinite(value)
      or not _within(value, low, high, low_open, high_open)):
    allowed = "None or a finite number" if optional else "a finite number"
    raise ValueError(f"{name}: got {value!r}, must be {allowed}"
                     f"{_bounds_text(low, high, low_open, high_open)}")


def every_field_real(config: Any) -> None:
  """Checks that every field of the dataclass `config` is a finite real number, of any sign
  (e.g. the scales of a reward's terms, each a reward or a penalty); see `real`."""
  for f in dataclasses.fields(config):
    real(f.name, getattr(config, f.name))


def reals(name: str, value: Any, shape: Optional[tuple[int, ...]] = None,
          low: Optional[float] = None, high: Optional[float] = None, low_open: bool = False,
          high_open: bool = False) -> np.ndarray:
  """Checks that `value` is a (nested) sequence of finite real numbers within the bounds.

  Args:
    name: the field's name, the start of the message.
    value: e.g. a tuple of per-joint values.
    shape: the required shape (e.g. `(3,)`, `(3, 3)`), or None for any.
    low, high, low_open, high_open: bounds on every element, as for `real`.

  Returns:
    `value` as a float64 array.

  Raises:
    ValueError: `name: got <value>, must be 3 finite numbers > 0` (or `a 3x3 array of ...`).
  """
  if shape is None:
    what = "finite numbers"
  elif len(shape) == 1:
    what = f"{shape[0]} finite numbers"
  else:
    what = f"a {'x'.join(map(str, shape))} array of finite numbers"
  message = f"{name}: got {value!r}, must be {what}{_bounds_text(low, high, low_open, high_open)}"
  if isinstance(value, (str, bytes)):
    raise ValueError(message)
  try:
    array = np.asarray(value)
  except (ValueError, TypeError):  # ragged
    raise ValueError(message) from None
  if array.dtype == bool or not (np.issubdtype(array.dtype, np.integer)
                                 or np.issubdtype(array.dtype, np.floating)):
    raise ValueError(message)
  array = array.astype(np.float64)
  if shape is not None and array.shape != tuple(shape):
    raise ValueError(message)
  if not np.all(np.isfinite(array)) or not all(
      _within(x, low, high, low_open, high_open) for x in array.ravel()):
    raise ValueError(message)
  return array


def choice(name: str, value: Any, allowed: Collection[Any]) -> None:
  """Checks that `value` is one of `allowed`.

  Raises:
    ValueError: `name: got <value>, allowed (<a>, <b>, ...)`.
  """
  if value not in allowed:
    raise ValueError(f"{name}: got {value!r}, allowed {tuple(allowed)}")


def sizes(name: str, value: Any, low: int = 1) -> None:
  """Checks that `value` is a tuple of integers >= `low` (e.g. hidden layer widths).

  A list is refused too: configs are frozen and hashable, so their sequences are tuples.

  Raises:
    ValueError: `name: got <value>, must be a tuple of integers >= <low>`.
  """
  if not isinstance(value, tuple) or not all(_is_integer(v) and v >= low for v in value):
    raise ValueError(f"{name}: got {value!r}, must be a tuple of integers >= {low}")
