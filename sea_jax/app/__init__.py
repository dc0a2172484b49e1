"""The application: the `sea-jax` command, its training session, run directories and plots.

Modules:
  `cli`: argument parsing and dispatch (`sea-jax train|eval|render|bench`); errors as one line.
  `session`: the training session (`TrainSession`) on the one host loop
    (`sea_jax.agents.loop.run_chunks`), a run's config (`RunSpec`, `load_spec`), envs and
    trainer (`make_setup`), restoring verified checkpoints (`restore_state`).
  `evaluate`: `sea-jax eval` and `render` as functions (`evaluate_run`, `record_run`, ...).
  `runs`: run directories, config files, metrics and orbax checkpoints with checksums.
  `plots`: learning curves and episode plots.

The top layer: nothing in sea_jax imports it. Importing it has no side effects.
"""
