"""Actor and critic networks shared by sea_jax's agents.

Each network is a `Network(init, apply)` pair of pure functions over a flax parameter pytree, built
on Brax's `brax.training.networks` (its `MLP` module and `make_q_network`), so sea_jax does not
carry its own copy of an MLP. Observations are passed in already normalized: the agent normalizes
a batch once and feeds it to both the actor and the critics.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
from brax.training import networks as brax_networks
from flax import linen

Params = Any

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": linen.relu,
    "elu": linen.elu,
    "swish": linen.swish,
    "tanh": linen.tanh,
}
"""Hidden-layer activations by name (for configs and the CLI)."""


class Network(NamedTuple):
  """A network's pure functions.

  Attributes:
    init: `init(rng) -> params`.
    apply: `apply(params, *inputs) -> outputs` (see the factory for the shapes).
  """

  init: Callable[[jax.Array], Params]
  apply: Callable[..., jax.Array]


def make_deterministic_actor(
    obs_size: int,
    action_size: int,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
    final_init_scale: float = 3e-3,
    layer_norm: bool = False,
) -> Network:
  """Deterministic policy `mu(s) = tanh(MLP(s))`, actions in `[-1, 1]` (DDPG, TD3).

  The output layer starts uniform in `[-final_init_scale, final_init_scale]`, as in Lillicrap et
  al. (3e-3), so the first actions sit near the middle of the range instead of at its limits: a
  saturated tanh has no gradient, which is one way a DDPG actor gets stuck at max/min torque.

  Args:
    obs_size: observation size.
    action_size: action size.
    hidden_sizes: widths of the hidden layers.
    activation: a key of `ACTIVATIONS`.
    final_init_scale: half-width of the output layer's uniform initialization.
    layer_norm: LayerNorm after each hidden activation.

  Returns:
    `init(rng) -> params`; `apply(params, obs [..., obs_size]) -> action [..., action_size]`.
  """
  module = brax_networks.MLP(
      layer_sizes=list(hidden_sizes) + [action_size],
      activation=ACTIVATIONS[activation],
      output_kernel_init=_uniform(final_init_scale),
      layer_norm=layer_norm,
  )

  def init(rng: jax.Array) -> Params:
    return module.init(rng, jnp.zeros((1, obs_size)))

  def apply(params: Params, obs: jax.Array) -> jax.Array:
    return jnp.tanh(module.apply(params, obs))

  return Network(init=init, apply=apply)


def make_critic(
    obs_size: int,
    action_size: int,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
    num_critics: int = 1,
    layer_norm: bool = False,
) -> Network:
  """An ensemble of `num_critics` independent Q networks `Q_i(s, a) = MLP_i([s, a])`.

  Args:
    obs_size: observation size.
    action_size: action size.
    hidden_sizes: widths of the hidden layers of each critic.
    activation: a key of `ACTIVATIONS`.
    num_critics: 1 for DDPG, 2 for TD3's twin critics.
    layer_norm: LayerNorm after each hidden activation.

  Returns:
    `init(rng) -> params`;
    `apply(params, obs [B, obs_size], action [B, action_size]) -> q [B, num_critics]`.
  """
  net = brax_networks.make_q_network(
      obs_size, action_size, hidden_layer_sizes=tuple(hidden_sizes),
      activation=ACTIVATIONS[activation], n_critics=num_critics, layer_norm=layer_norm)

  def apply(params: Params, obs: jax.Array, action: jax.Array) -> jax.Array:
    return net.apply(None, params, obs, action)  # no preprocessing: obs come normalized

  return Network(init=net.init, apply=apply)


def _uniform(scale: float) -> Callable[..., jax.Array]:
  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -scale, scale)
  return init


def make_brax_policy(inference_fn: Callable[..., Any]) -> Callable[..., Any]:
  """`make_policy(params, deterministic=True) -> policy` from a Brax inference function
  (`make_inference_fn` of Brax's PPO or SAC networks).

  Brax's inference functions take `(normalizer, policy)` parameters; `params` may hold more
  after those two (PPO's `(normalizer, policy, value)`: the value is not needed to act).
  """
  def make_policy(params, deterministic: bool = True):
    return inference_fn((params[0], params[1]), deterministic=deterministic)
  return make_policy
