"""Simulation: the SEA arm's MJCF model, its pure dynamics, the fused physics backend, rendering.

Modules:
  `model`: `ArmConfig`, `make_model`, name-based indices (`ArmIndex`), `arm_geometry`, and the
    insert task's fixture (`InsertFixture`).
  `contact`: contact normal forces as MuJoCo computes them, from MJX and native data.
  `dynamics`: spring laws, eq. (2) of the SEA paper, the arm's gravity torque (pure functions).
  `fused`: the fused elementwise physics backend with MJX's API (`put_model`, `make_data`, `step`).
  `render`: offscreen frames of the arm and GIF/MP4 writing.

The lowest layer: imports nothing else of sea_jax.
"""

from sea_jax.sim import contact, dynamics, fused, model, render

__all__ = ["contact", "dynamics", "fused", "model", "render"]
