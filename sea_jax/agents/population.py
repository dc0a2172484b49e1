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

Equality with the run alone: same keys, same env steps, same episodes; the float32 arithmetic
agrees to rounding, not bitwise, on XLA:CPU (a batched reduction or product may sum in another
order than the unbatched one; `tests/test_population.py` measures it).

Not yet: sweeps over hyperparameters. The agents' learning rates, entropy costs and discounts
are Python constants of their programs, so members that differ in them are different programs;
a sweep in one program needs them as traced state (e.g. `optax.inject_hyperparams`) first.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sea_jax.agents import loop
from sea_jax.envs import evaluation

MEMBER = "member/{i}/{name}"
"""Name of member `i`'s copy of metric `name`."""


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


def vmap_evaluation(evaluate_fn):
  """A population's `evaluate_fn(stacked params) -> metrics` from one member's (e.g.
  `loop.task_spec_evaluation`): every member evaluated on the same episodes, one program."""
  batched = jax.vmap(evaluate_fn)
  return lambda params: evaluation_summary(batched(params))


def member_keys(seeds: Sequence[int]) -> jax.Array:
  """`[N, 2]`: `jax.random.PRNGKey(seed)` of each member, as a run alone starts from."""
  return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


def check_seeds(seeds: Sequence[int]) -> tuple[int, ...]:
  """The seeds of a population: at least one, distinct integers >= 0.

  Raises:
    ValueError: one line naming the bad value.
  """
  items = tuple(seeds) if isinstance(seeds, (list, tuple, np.ndarray)) else None
  if (not items or len(set(items)) != len(items)
      or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0
                 for s in items)):
    raise ValueError(f"seeds: got {seeds!r}, expected distinct integers >= 0 (at least one), "
                     "e.g. (0, 1, 2)")
  return tuple(int(s) for s in items)


def make_population(trainer: loop.Trainer, seeds: Sequence[int]) -> loop.Trainer:
  """A `loop.Trainer` whose state is the members' states side by side (see the module doc).

  `init(rng)` ignores `rng`: the members start from their seeds' keys. `make_policy`,
  `policy_env` and `nominal` are a member's (`member(params, i)` selects one from
  `policy_params(state)`, which holds all of them); `env_steps` is the trainer's, which reads
  the first member's counter of a stacked state (all members step alike); `config` is the
  trainer's.

  Raises:
    ValueError: bad `seeds` (`check_seeds`).
  """
  seeds = check_seeds(seeds)
  keys = member_keys(seeds)
  init_all = jax.vmap(trainer.init)
  chunk_all = jax.vmap(trainer.chunk)
  evaluate_params = vmap_evaluation(trainer.evaluate_params)

  def init(rng: Optional[jax.Array] = None):
    del rng  # the members' own keys
    return init_all(keys)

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
                      policy_env=trainer.policy_env, nominal=trainer.nominal)


def train(make_trainer, config, env, seeds: Sequence[int],
          progress_fn: Optional[loop.ProgressFn] = None, eval_env=None,
          ) -> tuple[Any, Any, dict[str, float]]:
  """Trains a population of `config` on `env`, one member per seed, in one program: the agents'
  `train` (`base.train`) for many seeds at once.

  Not pure: runs chunks on the devices and calls `progress_fn(env_steps, metrics)` on the host
  between them (metrics as `make_population` names them).

  Returns:
    `(make_policy, params, metrics)`: a member's `make_policy`, the members' policy parameters
    stacked (numpy; `member(params, i)`), and the last chunk's and evaluation's metrics.
  """
  pop = make_population(make_trainer(config, env, eval_env), seeds)
  state, metrics = loop.run_chunks(pop, progress_fn=progress_fn)
  return pop.make_policy, pop.policy_params(state), metrics
