"""Every Python example in README.md runs as written, top to bottom in one namespace per section.

Blocks run in order, sharing names within a `##` section (a section's later blocks build on its
earlier ones, as a reader would run them). A block preceded by `<!-- readme-test: skip (reason) -->`
is not run (e.g. `jax.distributed.initialize`, which needs a cluster). Training calls run in shape
mode: `loop.run_chunks` traces the trainer's `init`, `chunk` and evaluation with `jax.eval_shape`
instead of running them, so an example's names, arguments and return values are checked without
its minutes of training (the training itself is tested in test_ppo_sac.py and test_ddpg.py).
"""

import os
import pathlib
import re

import jax
import numpy as np
import pytest

from sea_jax.agents import loop

ROOT = pathlib.Path(__file__).resolve().parent.parent
SKIP = "<!-- readme-test: skip"


def _blocks():
  """`(section, first line, code, skipped)` of every ```python block of README.md."""
  section, out = "", []
  lines = (ROOT / "README.md").read_text().splitlines()
  i = 0
  while i < len(lines):
    line = lines[i]
    if line.startswith("## "):
      section = line[3:].strip()
    if line.strip() == "```python":
      skipped = i > 0 and lines[i - 1].strip().startswith(SKIP)
      j = i + 1
      while lines[j].strip() != "```":
        j += 1
      out.append((section, i + 1, "\n".join(lines[i + 1:j]), skipped))
      i = j
    i += 1
  return out


def _sections():
  sections: dict[str, list] = {}
  for section, lineno, code, skipped in _blocks():
    sections.setdefault(section, []).append((lineno, code, skipped))
  return sections


def _shape_only_run_chunks(trainer, rng=None, progress_fn=None, start=None, **kwargs):
  """`loop.run_chunks` in shape mode: init, chunk and evaluation traced, not run."""
  del progress_fn, start, kwargs
  rng = jax.random.PRNGKey(trainer.config.seed) if rng is None else rng
  state = jax.eval_shape(trainer.init, rng)
  state, metrics = jax.eval_shape(trainer.chunk, state)
  zeros = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), state)
  metrics = {k: 0.0 for k in metrics}
  metrics["eval/episode_success"] = 0.0
  return zeros, metrics


def test_readme_has_examples():
  blocks = _blocks()
  assert len(blocks) >= 8
  assert sum(not s for *_, s in blocks) >= 7


@pytest.mark.parametrize("section", sorted(_sections()))
def test_readme_section_runs(section, monkeypatch, tmp_path):
  monkeypatch.chdir(ROOT)  # examples name repository paths (tests/data/...)
  monkeypatch.setattr(loop, "run_chunks", _shape_only_run_chunks)
  namespace: dict = {"__name__": "__readme__"}
  for lineno, code, skipped in _sections()[section]:
    if skipped:
      continue
    try:
      exec(compile(code, f"README.md:{lineno}", "exec"), namespace)
    except Exception as e:  # name the block, not this test's line
      raise AssertionError(f"README.md line {lineno} ({section}): {type(e).__name__}: {e}") from e
