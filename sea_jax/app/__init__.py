"""The application: the `sea-jax` command, its training session, run directories and plots.

Modules:
  `cli`: argument parsing and dispatch (`sea-jax train|eval|render|bench`).
  `runs`: run directories, config files, metrics and orbax checkpoints.
  `plots`: learning curves and episode plots.

The top layer: nothing in sea_jax imports it.
"""
