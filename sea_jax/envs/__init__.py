"""TASK_SPEC's tasks as Brax environments, their evaluation and the baseline controllers.

Modules:
  `env`: `SeaEnv`, `EnvConfig`, the success test (`success`, `wrap_error`) and task constants.
  `insert`: `InsertEnv`, TASK_SPEC v2's `insert` contact task, its success test and baselines.
  `make`: `make_env(config)`, the env class of any task.
  `evaluation`: TASK_SPEC's evaluation (256 episodes, fixed seed) and recorded episodes.
  `wrappers`: Brax's training wrappers with a fresh auto-reset.
  `randomization`: domain randomization in Brax's signature.
  `baselines`: the classical PD along a quintic reference as an env policy.
  `model_based`: the arm's Markov state, an exact differentiable control step, iLQR planned per
    episode as an env policy (exact or fitted linearizations).
  `gym`: Gymnasium env and vector env (imported on its own: `import sea_jax.envs.gym` registers
    `sea_jax/Reach-v1` and `sea_jax/Seed-v1`).
"""

from sea_jax.envs import (baselines, env, evaluation, insert, make, model_based, randomization,
                          wrappers)

__all__ = ["baselines", "env", "evaluation", "insert", "make", "model_based", "randomization",
           "wrappers"]
