"""The shared config validators (`sea_jax.sim.validate`) and their use in every config.

Every public frozen dataclass of the library layers (`sim`, `control`, `envs`, `agents`; not the
pytrees of traced values) is found by walking the package, and every float field of each (found
from its type hints: `float`, `Optional[float]`, tuples of floats) is set to NaN, +inf and -inf
in turn: each must be refused with a `ValueError` whose message starts with the field's name. A new config, or a new float
field of an old one, is covered without editing this file.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import math
import pathlib
import pkgutil
import typing

import numpy as np
import pytest

import sea_jax
from sea_jax.sim import model
from sea_jax.sim import validate

LIBRARY_LAYERS = ("sim", "control", "envs", "agents")
"""The subpackages whose configs users build (the `app` layer parses them from the command line)."""


# --------------------------------------------------------------------------------- validators


@pytest.mark.parametrize("call, message", [
    (lambda: validate.integer("n", 0, low=1), "n: got 0, must be an integer >= 1"),
    (lambda: validate.integer("n", True, low=0), "n: got True, must be an integer >= 0"),
    (lambda: validate.integer("n", 2.0, low=0), "n: got 2.0, must be an integer >= 0"),
    (lambda: validate.integer("n", 5, low=0, high=4), "n: got 5, must be an integer in [0, 4]"),
    (lambda: validate.integer("n", -1, low=1, optional=True),
     "n: got -1, must be None or an integer >= 1"),
    (lambda: validate.real("lr", math.inf, low=0, low_open=True),
     "lr: got inf, must be a finite number > 0"),
    (lambda: validate.real("lr", 0.0, low=0, low_open=True),
     "lr: got 0.0, must be a finite number > 0"),
    (lambda: validate.real("g", math.nan), "g: got nan, must be a finite number"),
    (lambda: validate.real("g", -math.inf), "g: got -inf, must be a finite number"),
    (lambda: validate.real("g", "1.0"), "g: got '1.0', must be a finite number"),
    (lambda: validate.real("g", False), "g: got False, must be a finite number"),
    (lambda: validate.real("gamma", 1.0, low=0, high=1, high_open=True),
     "gamma: got 1.0, must be a finite number in [0, 1)"),
    (lambda: validate.real("tau", 0.0, low=0, high=1, low_open=True),
     "tau: got 0.0, must be a finite number in (0, 1]"),
    (lambda: validate.real("x", 2.5, high=2),  "x: got 2.5, must be a finite number <= 2"),
    (lambda: validate.real("clip", -math.inf, low=0, low_open=True, optional=True),
     "clip: got -inf, must be None or a finite number > 0"),
    (lambda: validate.reals("K", (math.inf,) * 3, (3,), low=0, low_open=True),
     "K: got (inf, inf, inf), must be 3 finite numbers > 0"),
    (lambda: validate.reals("K", (1.0, 2.0), (3,)), "K: got (1.0, 2.0), must be 3 finite numbers"),
    (lambda: validate.reals("I", ((1.0, 1.0), (1.0, 1.0)), (2, 3)),
     "I: got ((1.0, 1.0), (1.0, 1.0)), must be a 2x3 array of finite numbers"),
    (lambda: validate.reals("K", ((1.0,), (1.0, 2.0)), (2,)),
     "K: got ((1.0,), (1.0, 2.0)), must be 2 finite numbers"),
    (lambda: validate.reals("K", "abc", (3,)), "K: got 'abc', must be 3 finite numbers"),
    (lambda: validate.reals("K", (True, True, True), (3,)),
     "K: got (True, True, True), must be 3 finite numbers"),
    (lambda: validate.choice("mode", "velocity", ("torque", "position")),
     "mode: got 'velocity', allowed ('torque', 'position')"),
    (lambda: validate.sizes("hidden", [64]), "hidden: got [64], must be a tuple of integers >= 1"),
    (lambda: validate.sizes("hidden", (64, 0)),
     "hidden: got (64, 0), must be a tuple of integers >= 1"),
    (lambda: validate.sizes("hidden", (64, True)),
     "hidden: got (64, True), must be a tuple of integers >= 1"),
])
def test_validators_name_the_field_the_value_and_what_is_allowed(call, message):
  with pytest.raises(ValueError) as err:
    call()
  assert str(err.value) == message


def test_validators_accept_good_values():
  validate.integer("n", 0, low=0)
  validate.integer("n", np.int64(3), low=1, high=3)  # numpy integers are integers
  validate.integer("n", None, low=1, optional=True)
  validate.real("lr", 1e-3, low=0, low_open=True)
  validate.real("gamma", 0.0, low=0, high=1, high_open=True)  # closed end
  validate.real("tau", 1.0, low=0, high=1, low_open=True)
  validate.real("n", 3, low=0)  # an int is a real number
  validate.real("x", np.float32(-2.0))
  validate.real("x", None, optional=True)
  np.testing.assert_array_equal(validate.reals("K", [1, 2.5], (2,), low=0), [1.0, 2.5])
  validate.reals("I", ((1.0,) * 3,) * 3, (3, 3), low=0, low_open=True)
  validate.choice("mode", "torque", ("torque", "position"))
  validate.sizes("hidden", ())
  validate.sizes("hidden", (64, 64))


# --------------------------------------------------------------------------------- every config


OPTIONAL_PACKAGES = ("stable_baselines3", "torch")
"""Packages of the optional `compare` extra: a module that needs them is skipped where absent."""


def _library_configs() -> list[type]:
  """Every public frozen dataclass of the library layers that can be built from defaults.

  Flax `struct.dataclass` pytrees (e.g. `classical.PDGains`, `dmp.DMPParams`) are left out: their
  fields are traced values under jit and vmap, which `__post_init__` cannot check; the functions
  that build them on the host validate their input.
  """
  found = {}
  root = pathlib.Path(sea_jax.__file__).parent
  for layer in LIBRARY_LAYERS:
    for info in pkgutil.iter_modules([str(root / layer)]):
      try:
        module = importlib.import_module(f"sea_jax.{layer}.{info.name}")
      except ModuleNotFoundError as e:  # an optional extra (envs.sb3 needs Stable-Baselines3)
        if e.name and e.name.split(".")[0] in OPTIONAL_PACKAGES:
          continue
        raise
      for name, cls in vars(module).items():
        if (inspect.isclass(cls) and cls.__module__ == module.__name__
            and not name.startswith("_") and dataclasses.is_dataclass(cls)
            and cls.__dataclass_params__.frozen and not hasattr(cls, "_flax_dataclass")
            and all(f.default is not dataclasses.MISSING
                    or f.default_factory is not dataclasses.MISSING
                    for f in dataclasses.fields(cls) if f.init)):
          found[f"{module.__name__}.{name}"] = cls
  return [found[k] for k in sorted(found)]


def _has_float(tp) -> bool:
  return tp is float or any(_has_float(a) for a in typing.get_args(tp))


def _float_fields(cls) -> list[str]:
  hints = typing.get_type_hints(cls)
  return [f.name for f in dataclasses.fields(cls) if f.init and _has_float(hints[f.name])]


def _with_first_float(value, bad: float):
  """`value` (a default) with its first real number replaced by `bad` (None becomes `bad`)."""
  if value is None or isinstance(value, (int, float)):
    return bad
  if isinstance(value, tuple) and value:
    return (_with_first_float(value[0], bad),) + value[1:]
  raise TypeError(f"no float in {value!r}")


CONFIGS = _library_configs()
FLOAT_FIELDS = [(cls, name) for cls in CONFIGS for name in _float_fields(cls)]


def test_the_walk_finds_every_known_config():
  # A guard on the discovery itself: were it to find nothing, the test below would pass empty.
  names = {f"{c.__module__}.{c.__qualname__}" for c in CONFIGS}
  assert {"sea_jax.sim.model.ArmConfig", "sea_jax.sim.render.Camera",
          "sea_jax.envs.env.EnvConfig", "sea_jax.envs.env.RewardScales",
          "sea_jax.envs.randomization.DomainRandomization", "sea_jax.control.dmp.DMPConfig",
          "sea_jax.agents.base.RunConfig", "sea_jax.agents.ppo.PPOConfig",
          "sea_jax.agents.sac.SACConfig", "sea_jax.agents.ddpg.DDPGConfig"} <= names
  assert len(FLOAT_FIELDS) >= 60
  assert (model.ArmConfig, "gravity") in FLOAT_FIELDS


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "+inf", "-inf"])
@pytest.mark.parametrize("cls, name", FLOAT_FIELDS,
                         ids=[f"{c.__name__}.{n}" for c, n in FLOAT_FIELDS])
def test_every_float_field_of_every_config_refuses_non_finite_values(cls, name, bad):
  cls()  # the defaults are valid
  field = next(f for f in dataclasses.fields(cls) if f.name == name)
  default = (field.default if field.default is not dataclasses.MISSING
             else field.default_factory())
  with pytest.raises(ValueError) as err:
    cls(**{name: _with_first_float(default, bad)})
  message = str(err.value)
  assert message.startswith(f"{name}: got "), message
  assert "finite" in message, message  # refused as not finite, not for a bound it misses


def test_issue_16_examples():
  from sea_jax.envs import env as env_lib
  from sea_jax.agents import ddpg, ppo
  with pytest.raises(ValueError, match=r"^stiffness: got \(inf, inf, inf\), must be 3 finite"):
    model.ArmConfig(stiffness=(math.inf,) * 3)
  with pytest.raises(ValueError, match="^gravity: got nan"):
    model.ArmConfig(gravity=math.nan)
  with pytest.raises(ValueError, match="^learning_rate: got inf, must be a finite number > 0$"):
    ppo.PPOConfig(learning_rate=math.inf)
  with pytest.raises(ValueError, match="^kp: got inf"):
    env_lib.EnvConfig(kp=math.inf)
  with pytest.raises(ValueError, match="^noise_std: got inf"):
    ddpg.DDPGConfig(noise_std=math.inf)
