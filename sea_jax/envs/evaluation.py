"""Evaluation by TASK_SPEC's success test: batched deterministic episodes, and recorded trajectories.

A run "solves" a task when the deterministic policy succeeds on >= 90% of 256 evaluation episodes
drawn with the fixed evaluation seed `EVAL_SEED`. `evaluate` runs exactly that (batched, one
`lax.scan` over the episode), and `record_episode` keeps one episode's time series for plots.

Policies here are `policy_fn(state, rng) -> action` over one unbatched env `State` (so a classical
controller can read the episode's start and goal from `state.info`); `obs_policy` adapts a
Brax-style `policy(obs, rng) -> (action, extras)`.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State


EVAL_SEED = 20240611
"""TASK_SPEC's fixed evaluation seed (the keys of the 256 evaluation episodes derive from it)."""
EVAL_EPISODES = 256
SOLVE_RATE = 0.9
SATURATED = 0.99
"""|a| at or above which an action component counts as at its limit (`EvalResult.action_saturation`:
in torque mode, the motor torque at +-the torque limit, the source paper's DDPG failure signature)."""

PolicyFn = Callable[[State, jax.Array], jax.Array]


def obs_policy(policy) -> PolicyFn:
  """Adapts a Brax inference function `policy(obs, rng) -> (action, extras)`."""
  return lambda state, rng: policy(state.obs, rng)[0]


def state_policy(policy) -> PolicyFn:
  """Adapts a `policy(state) -> action` (e.g. `baselines.make_classical_policy`)."""
  return lambda state, rng: policy(state)


class EvalResult(NamedTuple):
  """Outcome of `evaluate` (arrays over episodes)."""

  success: jax.Array  # [E] the task's TASK_SPEC success test (`env.final_outcome`)
  final_error: jax.Array  # [E] the task's final error: max_i |wrap(q_i - g_i)|, rad (insert: m)
  final_speed: jax.Array  # [E] max_i |q_i'| at the last step, rad/s
  episode_return: jax.Array  # [E]
  peak_torque: jax.Array  # [E] max |tau_m| over the episode, Nm
  blowups: jax.Array  # [E] 1 where the physics blew up
  peak_contact_force: jax.Array | None = None  # [E] max contact normal force over the episode, N
  action_saturation: jax.Array | None = None  # [E] fraction of action components at the limit

  @property
  def success_rate(self) -> jax.Array:
    return jnp.mean(self.success.astype(jnp.float32))

  def summary(self) -> dict[str, float]:
    """Plain floats for logs: success rate and final-error statistics."""
    err = np.asarray(self.final_error)
    return {
        "success_rate": float(self.success_rate),
        "final_error_median": float(np.median(err)),
        "final_error_p90": float(np.percentile(err, 90)),
        "final_error_max": float(err.max()),
        "final_speed_median": float(np.median(np.asarray(self.final_speed))),
        "return_mean": float(np.mean(np.asarray(self.episode_return))),
        "peak_torque_max": float(np.max(np.asarray(self.peak_torque))),
        "blowups": float(np.sum(np.asarray(self.blowups))),
        "episodes": int(err.shape[0]),
        **({} if self.action_saturation is None else {
            "action_saturation_mean": float(np.mean(np.asarray(self.action_saturation)))}),
        **({} if self.peak_contact_force is None else {
            "peak_contact_force_median": float(np.median(np.asarray(self.peak_contact_force))),
            "peak_contact_force_max": float(np.max(np.asarray(self.peak_contact_force)))}),
    }


def evaluation_keys(num_episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED) -> jax.Array:
  """The reset keys of the evaluation episodes, `[num_episodes, 2]`; the first `n` keys of any
  number of episodes are `evaluation_keys(n, seed)` (JAX's partitionable Threefry splits each
  key from its index alone)."""
  return jax.random.split(jax.random.PRNGKey(seed), num_episodes)


SCREEN_EPISODES = 64
"""The screen of `sea-jax train`'s evaluations and of the time-to-solve benchmark (`agents.base.
RunConfig.eval_screen`): the first 64 of TASK_SPEC's 256 episodes, one of four blocks."""
SCREEN_Z = 3.0
"""Standard deviations of margin in `screen_threshold`."""


def screen_threshold(target: float, episodes: int, z: float = SCREEN_Z) -> float:
  """The success rate a screen of `episodes` episodes must reach for the whole evaluation to go
  on, given the rate `target` that the whole evaluation is held to (TASK_SPEC: 0.9): `target`
  less `z` binomial standard deviations of a policy that succeeds at exactly `target`,
  `target - z sqrt(target (1 - target) / episodes)` (at 0.9 and 64 episodes: 0.7875, so 51 of
  64 must succeed; at 1.0: 1.0, since one failure already misses it). The screen is a
  statistical test, not a proof: a policy that succeeds on exactly `target` of the task's
  episodes fails a screen of 64 with probability 0.38% at 0.9 (the binomial tail,
  P[X <= 50 | 64, 0.9]; z = 3 is 0.13% as a Gaussian tail), and is screened again at the next
  evaluation; a screened-out evaluation reports only its screen's episodes, which never meet
  `target`, so it never counts as solved."""
  return max(0.0, float(target) - z * math.sqrt(float(target) * (1.0 - float(target)) / episodes))


def evaluate(env, policy_fn: PolicyFn, num_episodes: int = EVAL_EPISODES,
             seed: int = EVAL_SEED) -> EvalResult:
  """Runs `num_episodes` full episodes of `env` under `policy_fn`, batched, and scores them.

  Pure and jittable (jit it at the call site with `env` and `policy_fn` closed over). The episode
  ends at `env.episode_length` control steps; an env that blew up keeps its last finite state and
  counts as a failure. The task's own success test scores it (`env.final_outcome`).

  Args:
    env: an unwrapped `SeaEnv` (any task, e.g. from `sea_jax.envs.make.make_env`).
    policy_fn: `policy_fn(state, rng) -> action`, unbatched.
    num_episodes: episodes, each with its own start and goal.
    seed: evaluation seed.
  """
  return evaluate_keys(env, policy_fn, evaluation_keys(num_episodes, seed))


def evaluate_keys(env, policy_fn: PolicyFn, keys: jax.Array) -> EvalResult:
  """`evaluate` of the episodes whose reset keys are `keys` (`[E, 2]`, e.g. a slice of
  `evaluation_keys`: episode `i` of an evaluation is the same episode in every evaluation
  with more than `i` episodes from the same seed)."""
  num_episodes = keys.shape[0]
  state = jax.vmap(env.reset)(keys)
  act_keys = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)

  def body(carry, t):
    state, ret, peak, dead, saturated, alive = carry
    rng = jax.vmap(lambda k: jax.random.fold_in(k, t))(act_keys)
    action = jax.vmap(policy_fn)(state, rng)
    # The env clips actions to [-1, 1] (NaN -> 0): count the components it applies at the limit.
    at_limit = jnp.abs(jnp.nan_to_num(action)) >= SATURATED
    saturated = saturated + jnp.where(dead, 0.0, jnp.mean(at_limit.astype(jnp.float32), axis=-1))
    alive = alive + jnp.where(dead, 0.0, 1.0)
    nstate = jax.vmap(env.step)(state, action)
    # Freeze an env once it blew up (done), so its failure is kept to the end.
    nstate = jax.tree.map(
        lambda n, o: jnp.where(jnp.reshape(dead, dead.shape + (1,) * (n.ndim - 1)), o, n),
        nstate, state)
    ret = ret + jnp.where(dead, 0.0, nstate.reward)
    peak = jnp.maximum(peak, nstate.metrics["max_torque"])
    dead = dead | (nstate.done > 0)
    return (nstate, ret, peak, dead, saturated, alive), None

  zeros = jnp.zeros(num_episodes)
  init = (state, zeros, zeros, jnp.zeros(num_episodes, bool), zeros, zeros)
  (state, ret, peak, dead, saturated, alive), _ = jax.lax.scan(
      body, init, jnp.arange(env.episode_length))
  js = jax.vmap(env.joint_state)(state.pipeline_state)
  outcome = jax.vmap(env.final_outcome)(state)
  speed = jnp.max(jnp.abs(js["qvel"]), axis=-1)
  return EvalResult(success=outcome.success & ~dead, final_error=outcome.final_error,
                    final_speed=speed, episode_return=ret, peak_torque=peak,
                    blowups=dead.astype(jnp.float32),
                    peak_contact_force=outcome.peak_contact_force,
                    action_saturation=saturated / jnp.maximum(alive, 1.0))


def record_episode(env, policy_fn: PolicyFn, episode: int = 0,
                   seed: int = EVAL_SEED) -> dict[str, jax.Array]:
  """One evaluation episode's time series, for plots and videos.

  Args:
    env: an unwrapped `SeaEnv`.
    policy_fn: unbatched policy.
    episode: which of the evaluation episodes (same keys as `evaluate`).
    seed: evaluation seed.

  Returns:
    Dict of `[T + 1, ...]` arrays: `time` s, `q`, `theta`, `qvel`, `thetavel` `[T+1, 3]`,
    `spring_torque`, `motor_torque` `[T+1, 3]` Nm, `goal` `[3]`, `reward` `[T+1]`, and `qpos`
    `[T+1, nq]` for rendering (and `mocap_pos` `[T+1, nmocap, 3]` where the model has mocap
    bodies, e.g. the insert task's displaced block).
  """
  key = evaluation_keys(episode + 1, seed)[episode]
  state = env.reset(key)
  act_key = jax.random.fold_in(key, 7)

  def frame(s):
    js = env.joint_state(s.pipeline_state)
    return {"time": s.pipeline_state.time, "q": js["q"], "theta": js["theta"],
            "qvel": js["qvel"], "thetavel": js["thetavel"],
            "spring_torque": env.spring_torques(s.pipeline_state, s.info.get("sys")),
            "motor_torque": s.info["ctrl"], "reward": s.reward, "qpos": s.pipeline_state.qpos,
            **({"mocap_pos": s.pipeline_state.mocap_pos} if env.mj_model.nmocap else {})}

  def body(s, t):
    s = env.step(s, policy_fn(s, jax.random.fold_in(act_key, t)))
    return s, frame(s)

  _, frames = jax.lax.scan(body, state, jnp.arange(env.episode_length))
  out = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), frame(state), frames)
  out["goal"] = state.info["goal"]
  return out


def host_policy(fn: Callable[[np.ndarray], np.ndarray], action_size: int = 3) -> PolicyFn:
  """Adapts a policy that runs on the host, outside JAX (e.g. a PyTorch network of
  Stable-Baselines3), so `evaluate` scores it on exactly TASK_SPEC's episodes.

  Not pure: `fn` is called through `jax.pure_callback`, once per control step for the whole
  batch of episodes (under `evaluate`'s vmap it receives `[num_episodes, obs_size]`).

  Args:
    fn: `fn(obs [B, obs_size] float32) -> action [B, action_size]`.
    action_size: the env's action size.
  """
  def call(obs):
    obs = np.asarray(obs, np.float32)
    batch = obs.reshape((-1, obs.shape[-1]))
    action = np.asarray(fn(batch), np.float32).reshape(obs.shape[:-1] + (action_size,))
    return action

  def policy(state, rng):
    del rng
    out = jax.ShapeDtypeStruct(state.obs.shape[:-1] + (action_size,), jnp.float32)
    return jax.pure_callback(call, out, state.obs.astype(jnp.float32), vmap_method="expand_dims")

  return policy
