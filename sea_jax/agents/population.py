"""Populations: many training runs of one agent in one compiled program (PureJaxRL's `vmap`).

    trainer = ppo.make_trainer(config, env)
    pop = population.make_population(trainer, seeds=(0, 1, 2, 3, 4, 5, 6, 7))
    state, metrics = loop.run_chunks(pop)        # the one host loop, unchanged
    params = population.member(pop.policy_params(state), 2)   # the third member's policy
    metrics["member/2/eval/success_rate"], metrics["population/best_member"]

Member `i` is the run `trainer` makes from `jax.random.PRNGKey(seeds[i])` (what `train` does
with `config.seed = seeds[i]`): the population's `init` and `chunk` are the trainer's under
`jax.vmap` over a leading member axis of every leaf of the `TrainState`, so its envs, networks,
optimizer states, replay buffers and counters are the members' side by side, one program
steps them all, and a checkpoint of the population is one pytree. What `vmap` buys on a CPU:
the members' small matrix products and env steps become larger batched ones (fewer, fuller
kernels; one dispatch and one host round trip per chunk for all of them) and one compile serves
every member.

Metrics (`Trainer.chunk`, `Trainer.evaluate_params`): every metric of a member under
`member/<i>/<name>`, and under its own `<name>` the median over the members, so the loop's
`stop_success_rate` (on `eval/episode_success`) stops when most members reach it: the project's
"solved" over training seeds (`benchmarks/time_to_solve.py`). An evaluation adds
`population/best_member` (highest success rate, then lowest median final error) and
`population/solved_members` (members with TASK_SPEC's success rate, `evaluation.SOLVE_RATE`).

Equality with the run alone: same keys, same env steps, same episodes. Under `vmap` (the
default, `batching="vmap"`) the float32 arithmetic agrees to rounding, not bitwise, on XLA:CPU
(a batched reduction or product may sum in another order than the unbatched one).
`batching="sequential"` runs the members one after another inside the same one program
(`jax.lax.map` over the member axis: each member's chunk is the run alone's computation on its
slice of the state), so a member ends bitwise equal to the run alone, and a screened
evaluation screens each member on its own; it gives up the batched kernels (8 PPO or DDPG
members on 2 CPU cores: 1.39x and 1.67x slower than under `vmap`, README "Populations").
`tests/test_population.py` checks both.

Sweeps: where an agent keeps settings in its state rather than as constants of its program
(`Trainer.hyperparams`: PPO's learning rate, entropy cost, discount, GAE lambda, clip range,
value-loss weight and reward scale), members may differ in them:

    pop = population.make_population(trainer, seeds=(0, 1),
                                     sweep={"entropy_cost": (1e-3, 1e-2)})   # 4 members
    population.member_grid((0, 1), {"entropy_cost": (1e-3, 1e-2)})[3]
    # Member(seed=1, hyperparams={'entropy_cost': 0.01})

Every setting of the sweep (the product of its values, in the order given) runs with every seed;
a member starts as the run alone with that seed and its settings in place of the config's.
Settings that change shapes (network widths, envs) or the program (objectives, schedules) are
not sweepable in one program.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sea_jax.agents import loop
from sea_jax.envs import evaluation
from sea_jax.sim import validate

MEMBER = "member/{i}/{name}"
"""Name of member `i`'s copy of metric `name`."""

BATCHINGS = ("vmap", "sequential")
"""How a population's program runs its members: side by side under `jax.vmap` (batched kernels;
equal to the runs alone to float32 rounding), or one after another under `jax.lax.map` (bitwise
the runs alone)."""


def check_batching(batching: str) -> str:
  """`batching` if it is one of `BATCHINGS`.

  Raises:
    ValueError: one line naming the bad value and the allowed ones.
  """
  validate.choice("batching", batching, BATCHINGS)
  return batching


def over_members(fn, batching: str = "vmap"):
  """`fn(*args)` of one member as a function of the members' stacked `args` (leading axis):
  `jax.vmap(fn)`, or for `batching="sequential"` `jax.lax.map` of it (the members one after
  another in one program, each computed as alone)."""
  if check_batching(batching) == "vmap":
    return jax.vmap(fn)
  return lambda *args: jax.lax.map(lambda one: fn(*one), args)


def member(tree: Any, i: int) -> Any:
  """Member `i` of a population's pytree (state, host params or stacked metrics)."""
  return jax.tree.map(lambda x: x[i], tree)


def member_metrics(metrics: Mapping[str, Any], i: int) -> dict[str, float]:
  """Member `i`'s metrics (their plain names) from a population's flat metrics."""
  prefix = MEMBER.format(i=i, name="")
  return {k[len(prefix):]: v for k, v in metrics.items() if k.startswith(prefix)}


def summarize(stacked: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
  """Flat scalar metrics of stacked ones (`[N]` each): each member's under `member/<i>/<name>`
  and the median over the members under `<name>` (jittable)."""
  out = {}
  for name, values in stacked.items():
    values = jnp.asarray(values)
    out[name] = jnp.median(values.astype(jnp.float32)).astype(values.dtype)
    for i in range(values.shape[0]):
      out[MEMBER.format(i=i, name=name)] = values[i]
  return out


def best_member(stacked: Mapping[str, jax.Array]) -> jax.Array:
  """Index of the member with the highest `eval/success_rate`, ties broken by the lowest
  `eval/final_error_median` (jittable)."""
  success = jnp.asarray(stacked["eval/success_rate"])
  error = jnp.asarray(stacked["eval/final_error_median"])
  # Lexicographic: success first; the error only decides among the best successes.
  return jnp.argmin(jnp.where(success == jnp.max(success), error, jnp.inf))


def evaluation_summary(stacked: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
  """`summarize` of an evaluation's stacked metrics, with `population/best_member` and
  `population/solved_members`."""
  out = summarize(stacked)
  if "eval/success_rate" in stacked:
    out["population/best_member"] = best_member(stacked).astype(jnp.float32)
    out["population/solved_members"] = jnp.sum(
        jnp.asarray(stacked["eval/success_rate"]) >= evaluation.SOLVE_RATE).astype(jnp.float32)
  return out


def members_evaluation(evaluate_fn, batching: str = "vmap"):
  """A population's `evaluate_fn(stacked params) -> metrics` from one member's (e.g.
  `loop.task_spec_evaluation`): every member evaluated on the same episodes, one program
  (`over_members`: batched under `vmap`, or one member after another; a screened evaluation
  screens each member alone only then, since under `vmap` its loop runs every member's blocks
  while any member goes on)."""
  each = over_members(evaluate_fn, batching)
  return lambda params: evaluation_summary(each(params))


def member_keys(seeds: Sequence[int]) -> jax.Array:
  """`[N, 2]`: `jax.random.PRNGKey(seed)` of each member, as a run alone starts from."""
  return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


def check_seeds(seeds: Sequence[int]) -> tuple[int, ...]:
  """The seeds of a population: at least one, distinct integers >= 0.

  Raises:
    ValueError: one line naming the bad value.
  """
  items = tuple(seeds) if isinstance(seeds, (list, tuple, range, np.ndarray)) else None
  if (not items or len(set(items)) != len(items)
      or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0
                 for s in items)):
    raise ValueError(f"seeds: got {seeds!r}, expected distinct integers >= 0 (at least one), "
                     "e.g. (0, 1, 2)")
  return tuple(int(s) for s in items)


@dataclasses.dataclass(frozen=True)
class Member:
  """One run of a population: its seed and the settings it has in place of the config's."""

  seed: int
  hyperparams: dict[str, float] = dataclasses.field(default_factory=dict)

  def describe(self) -> str:
    """`seed 3, entropy_cost=0.01`."""
    return ", ".join([f"seed {self.seed}"] + [f"{k}={v:g}" for k, v in self.hyperparams.items()])


def check_sweep(sweep: Optional[Mapping[str, Sequence[float]]], names: Sequence[str]
                ) -> dict[str, tuple[float, ...]]:
  """A sweep: each field one of `names` (the trainer's `hyperparams`), with distinct finite
  values (at least one each).

  Raises:
    ValueError: one line naming the bad field or value and what is allowed.
  """
  if not sweep:
    return {}
  out = {}
  for name, values in dict(sweep).items():
    if name not in names:
      allowed = ", ".join(names) if names else "none (this agent keeps no setting in its state)"
      raise ValueError(f"sweep: got field {name!r}, sweepable: {allowed}")
    items = tuple(values) if isinstance(values, (list, tuple, np.ndarray)) else ()
    if (not items or not all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
                             and math.isfinite(float(v)) for v in items)
        or len(set(float(v) for v in items)) != len(items)):
      raise ValueError(f"sweep: {name}: got {values!r}, expected distinct finite numbers "
                       "(at least one), e.g. (1e-3, 3e-3)")
    out[name] = tuple(float(v) for v in items)
  return out


def member_grid(seeds: Sequence[int], sweep: Optional[Mapping[str, Sequence[float]]] = None,
                names: Optional[Sequence[str]] = None) -> tuple[Member, ...]:
  """The members of a population: every setting of `sweep` (the product of its fields'
  values, the first field slowest) with every seed; without a sweep, one member per seed.

  Raises:
    ValueError: bad `seeds` (`check_seeds`) or `sweep` (`check_sweep` against `names`, the
      trainer's `hyperparams`; default: the sweep's own fields).
  """
  seeds = check_seeds(seeds)
  sweep = check_sweep(sweep, tuple(sweep or ()) if names is None else names)
  settings = [dict(zip(sweep, values)) for values in itertools.product(*sweep.values())]
  return tuple(Member(seed, setting) for setting in settings for seed in seeds)


def make_population(trainer: loop.Trainer, seeds: Sequence[int],
                    sweep: Optional[Mapping[str, Sequence[float]]] = None,
                    batching: str = "vmap") -> loop.Trainer:
  """A `loop.Trainer` whose state is the members' states side by side (see the module doc),
  stepped by one program that runs them under `jax.vmap` or, with `batching="sequential"`, one
  after another (`over_members`; the state and its checkpoints are the same either way).

  `init(rng)` ignores `rng`: the members start from their seeds' keys, with their settings of
  `sweep` (`member_grid`; `trainer.set_hyperparams`). `make_policy`, `policy_env` and `nominal`
  are a member's (`member(params, i)` selects one from `policy_params(state)`, which holds all
  of them); `env_steps` is the trainer's, which reads the first member's counter of a stacked
  state (all members step alike); `config` is the trainer's.

  Raises:
    ValueError: bad `seeds` (`check_seeds`), `sweep` (`check_sweep`) or `batching`
      (`check_batching`).
  """
  check_batching(batching)
  members = member_grid(seeds, sweep, trainer.hyperparams)
  if dataclasses.is_dataclass(trainer.config):  # each value as the config would take it
    for name, values in (sweep or {}).items():
      for value in values:
        try:
          dataclasses.replace(trainer.config, **{name: value})
        except ValueError as e:
          raise ValueError(f"sweep: {e}") from None
  seeds = tuple(m.seed for m in members)
  keys = member_keys(seeds)
  values = {name: jnp.asarray([m.hyperparams[name] for m in members], jnp.float32)
            for name in members[0].hyperparams}
  chunk_all = over_members(trainer.chunk, batching)
  evaluate_params = members_evaluation(trainer.evaluate_params, batching)

  def init_one(key, setting):
    state = trainer.init(key)
    return trainer.set_hyperparams(state, setting) if setting else state

  init_all = over_members(init_one, batching)

  def init(rng: Optional[jax.Array] = None):
    del rng  # the members' own keys
    return init_all(keys, values)

  def chunk(state):
    state, metrics = chunk_all(state)
    return state, summarize(metrics)

  def evaluate(state, rng: Optional[jax.Array] = None):
    del rng
    return evaluate_params(policy_params(state))

  def policy_params(state):
    # The agents' policy parameters are fields of the state, so the trainer's view of a stacked
    # state is the stacked parameters.
    params = trainer.policy_params(state)
    sizes = {np.shape(x)[0] for x in jax.tree.leaves(params)}
    if sizes != {len(seeds)}:
      raise ValueError(f"policy_params: leading sizes {sorted(sizes)}, expected the "
                       f"{len(seeds)} members")
    return params

  return loop.Trainer(init=init, chunk=chunk, evaluate=evaluate, make_policy=trainer.make_policy,
                      policy_params=policy_params, evaluate_params=evaluate_params,
                      env_steps=trainer.env_steps, mesh=trainer.mesh, config=trainer.config,
                      policy_env=trainer.policy_env, nominal=trainer.nominal,
                      hyperparams=trainer.hyperparams)


def train(make_trainer, config, env, seeds: Sequence[int],
          progress_fn: Optional[loop.ProgressFn] = None, eval_env=None,
          sweep: Optional[Mapping[str, Sequence[float]]] = None, batching: str = "vmap",
          ) -> tuple[Any, Any, dict[str, float]]:
  """Trains a population of `config` on `env`, one member per seed (and setting of `sweep`), in
  one program: the agents' `train` (`base.train`) for many seeds at once.

  Not pure: runs chunks on the devices and calls `progress_fn(env_steps, metrics)` on the host
  between them (metrics as `make_population` names them).

  Returns:
    `(make_policy, params, metrics)`: a member's `make_policy`, the members' policy parameters
    stacked (numpy; `member(params, i)`), and the last chunk's and evaluation's metrics.
  """
  pop = make_population(make_trainer(config, env, eval_env), seeds, sweep, batching)
  state, metrics = loop.run_chunks(pop, progress_fn=progress_fn)
  return pop.make_policy, pop.policy_params(state), metrics
