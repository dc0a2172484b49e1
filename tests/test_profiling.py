"""Where a chunk's time goes (`sea_jax.agents.profiling`): scopes, trace, every agent's marks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import probe_envs
from sea_jax.agents import ddpg, demo_dpg, ppo, profiling, sac


def _toy_chunk(x):
  """A heavy 'env' piece (a 256x256 matmul and sines), a light 'update' piece, in a scan."""
  def body(c, _):
    with jax.named_scope(profiling.ENV):
      y = jnp.sin(c[None, :].repeat(256, 0)) @ jnp.cos(c[:, None].repeat(256, 1))
    with jax.named_scope(profiling.UPDATE):
      z = jnp.tanh(y[0])
    return c + 1e-3 * z, None
  return jax.lax.scan(body, x, None, length=20)[0]


def test_scope_of_takes_the_innermost_known_scope():
  assert profiling.scope_of("jit(chunk)/while/body/update/replay/gather") == "replay"
  assert profiling.scope_of("jit(chunk)/while/body/env/mul") == "env"
  assert profiling.scope_of("jit(chunk)/while/body/add") == "other"
  assert profiling.scope_of("") == "other"


def test_fusions_get_the_scope_of_their_fused_instructions():
  x = jnp.linspace(0.0, 1.0, 256)
  compiled = jax.jit(_toy_chunk).lower(x).compile()
  ops = profiling.op_scopes(compiled.as_text())
  scopes = {scope for _, scope in ops.values()}
  assert {"env", "update"} <= scopes
  # Every dot of the program is the env's matmul; a fusion holding the sines is the env's too,
  # even where its root (the broadcast of `repeat`) is outside the scope.
  dots = [s for op, s in ops.values() if op == "dot"]
  assert dots and set(dots) == {"env"}
  hlo = compiled.as_text()
  sine_fusions = [name for name, (op, _) in ops.items() if op == "fusion" and any(
      "sine(" in line for line in _fused_body(hlo, name))]
  assert sine_fusions and {ops[n][1] for n in sine_fusions} == {"env"}


def _fused_body(hlo: str, fusion: str) -> list[str]:
  import re
  line = next(l for l in hlo.splitlines() if re.match(rf"\s*(ROOT\s+)?%?{re.escape(fusion)} =", l))
  called = re.search(r"calls=%?([^\s,]+)", line)[1]
  lines, inside = [], False
  for l in hlo.splitlines():
    if l and not l[0].isspace():
      inside = l.lstrip("%").startswith(called + " ")
    elif inside:
      lines.append(l)
  return lines


def test_chunk_breakdown_attributes_the_time_to_the_heavy_scope():
  x = jnp.linspace(0.0, 1.0, 256)
  compiled = jax.jit(_toy_chunk).lower(x).compile()
  out = profiling.chunk_breakdown(compiled, x)
  assert out["events"] >= 20 and out["chunk_s"] > 0 and out["ops_s"] > 0
  assert sum(out["scopes"].values()) == pytest.approx(1.0)
  assert out["scopes"]["env"] > 0.6, out  # the matmul dominates
  assert 0 < out["scopes"]["update"] < out["scopes"]["env"]
  assert out["scopes"]["policy"] == out["scopes"]["replay"] == 0.0


@pytest.mark.parametrize("agent", ["ppo", "sac", "ddpg", "demo_dpg"])
def test_every_agent_marks_the_pieces_of_its_chunk(agent):
  env = probe_envs.ConstantReward(episode_length=4)
  small = dict(num_envs=4, eval_episodes=2)
  make, config = {
      "ppo": (ppo.make_trainer, ppo.PPOConfig(
          **small, unroll_length=2, num_minibatches=2, iterations_per_chunk=1,
          policy_hidden_sizes=(4,), value_hidden_sizes=(4,))),
      "sac": (sac.make_trainer, sac.SACConfig(
          **small, steps_per_chunk=2, batch_size=4, replay_size=16, min_replay_size=4,
          hidden_sizes=(4,))),
      "ddpg": (ddpg.make_trainer, ddpg.DDPGConfig(
          **small, steps_per_chunk=2, batch_size=4, replay_size=16, warmup_steps=0,
          actor_hidden_sizes=(4,), critic_hidden_sizes=(4,))),
      "demo_dpg": (demo_dpg.make_trainer, demo_dpg.DemoDPGConfig(
          **small, steps_per_chunk=2, batch_size=4, replay_size=16, use_replay=True,
          features="obs", hidden_sizes=(4,))),
  }[agent]
  trainer = make(config, env, eval_env=env)
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  expected = {"env", "policy", "update"} | ({"replay"} if agent != "ppo" else set())
  assert profiling.marked_scopes(trainer.chunk, state) == expected


def test_breakdown_table_names_the_bottleneck():
  result = {"chunk_s": 1.0, "host_s": 0.1, "compile_chunk_s": 5.0, "compile_eval_s": 2.0,
            "eval_s": 0.5, "env_steps_per_chunk": 1000,
            "seconds": {"env": 0.2, "policy": 0.05, "update": 0.6, "replay": 0.05,
                        "other": 0.1, "host": 0.1, "evaluation": 0.5}}
  assert profiling.bottleneck(result) == "update"
  table = profiling.format_breakdown([("ddpg seed", result)])
  assert "ddpg seed" in table and table.splitlines()[-1].endswith("update")
  assert "54.5%" in table  # update: 0.6 of the chunk's 1.1 s (chunk and host transfers)
  assert " - " in table  # no compile phases
  phased = {**result, "compile_phases_s": {"trace": 1.25, "lower": 0.5, "xla": 3.25}}
  assert "1.2/0.5/3.2" in profiling.format_breakdown([("ddpg seed", phased)])


def test_compile_phases_times_trace_lower_and_xla_and_compiles_the_function():
  compiled, phases = profiling.compile_phases(lambda x, y: (x * y).sum(), jnp.ones(3),
                                              jnp.full(3, 2.0), donate_argnums=(0,))
  assert set(phases) == {"trace", "lower", "xla"} and all(v > 0 for v in phases.values())
  assert float(compiled(jnp.ones(3), jnp.full(3, 2.0))) == 6.0


def test_compile_profile_splits_xla_into_its_serial_phases_and_parallel_codegen():
  # A program this process's cache has never seen (the tests' persistent compilation cache
  # would serve it without XLA: no compile events): a constant of this run in it.
  salt = float(np.random.default_rng().integers(1, 2**20))

  def fn(x, y):  # a few distinct kernels: a matmul, a reduction, elementwise chains
    z = jnp.tanh(x @ y) * 2.0 + jnp.sin(x + salt)
    return z.sum(axis=0), jnp.exp(z).max()

  x = jnp.ones((16, 16))
  compiled, phases, xla = profiling.compile_profile(fn, x, x)
  assert set(phases) == {"trace", "lower", "xla"}
  np.testing.assert_allclose(compiled(x, x)[1], fn(x, x)[1], rtol=1e-5)
  # XLA:CPU's own events on this jaxlib: each serial piece inside the compile's wall time.
  assert xla["compiled_by_xla"] and xla["wall_s"] == phases["xla"] and xla["cpu_s"] > 0
  serial = [xla[k] for k in ("hlo_passes_s", "thunk_emission_s", "codegen_s")]
  assert all(v is not None and v > 0 for v in serial) and sum(serial) <= xla["wall_s"]
  assert xla["codegen_tasks"] >= 2 and xla["fusions"] >= 1
  assert 0 < xla["fusion_emitter_cpu_s"] <= xla["codegen_cpu_s"]
  # More distinct kernels, more code generation tasks.
  _, _, bigger = profiling.compile_profile(
      lambda x, y: [fn(x * k, y + k) for k in range(1, 9)], x, x)
  assert bigger["codegen_tasks"] > xla["codegen_tasks"]
  table = profiling.format_xla_compile([("small", xla), ("unknown", dict(
      xla, hlo_passes_s=None, codegen_tasks=None, codegen_cpu_s=None, fusions=None))])
  assert table.splitlines()[2].startswith("small") and f"{xla['codegen_tasks']:>6d}" in table
  assert table.splitlines()[3].count(" -") >= 4  # events this XLA does not name: "-"


def test_the_breakdown_benchmark_measures_an_agent_with_its_time_to_solve_settings():
  import importlib.util
  import pathlib
  path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "breakdown.py"
  spec = importlib.util.spec_from_file_location("breakdown", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  row = module.measure("td3", "reach", warm_chunks=1, quick=True)
  assert row["agent"] == "td3" and row["env_steps"] == row["env_steps_per_chunk"]  # 1 chunk
  assert set(row["seconds"]) == set(profiling.PIECES) | {"evaluation"}
  assert row["scopes"]["env"] > 0 and row["scopes"]["update"] > 0 and row["eval_s"] > 0
  assert row["bottleneck"] in profiling.PIECES
  phases = row["compile_phases_s"]
  assert set(phases) == {"trace", "lower", "xla"}
  assert row["compile_chunk_s"] == pytest.approx(sum(phases.values()))
  xla = row["compile_xla_profile"]  # the tests' cache may have served the chunk
  assert (xla["codegen_tasks"] > 10) if xla["compiled_by_xla"] else xla["codegen_tasks"] is None
