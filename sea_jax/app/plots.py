"""PNG plots of a run: its learning curve, and one episode of learned and classical control.

Both functions take plain host data (rows of `metrics.jsonl`; the dicts of
`sea_jax.envs.evaluation.record_episode`) and write one PNG through matplotlib's non-interactive Agg
backend, atomically (a temporary file, then `os.replace`), so a failed plot never leaves a broken
image in place of a good one.
"""

from __future__ import annotations

import io
import os
from typing import Any, Mapping, Sequence

import numpy as np

JOINTS = ("base yaw", "shoulder", "elbow")
JOINT_COLORS = ("tab:blue", "tab:orange", "tab:green")


def _figure(nrows: int, ncols: int, figsize: tuple[float, float], dpi: int, **subplot_kw):
  from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend
  fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
  axes = fig.subplots(nrows, ncols, squeeze=False, **subplot_kw)
  return fig, axes


def _save(fig, path: os.PathLike | str) -> None:
  from sea_jax.app import runs
  buf = io.BytesIO()
  fig.savefig(buf, format="png", dpi=fig.dpi)
  runs.write_atomic(path, buf.getvalue())


def learning_curve(rows: Sequence[Mapping[str, Any]], path: os.PathLike | str,
                   title: str = "") -> None:
  """Success rate, final error and return against env steps.

  Args:
    rows: `metrics.jsonl` rows, each with `env_steps`; evaluations carry `eval/success_rate`,
      `eval/final_error_median`, `eval/final_error_p90`; chunks carry the mean return of the
      training episodes that ended in them (see `training_return`).
    path: the PNG to write.
    title: figure title (e.g. the run's name).
  """
  fig, axes = _figure(3, 1, figsize=(7.0, 7.5), dpi=110, sharex=True)
  top, middle, bottom = axes[:, 0]
  steps = np.array([_num(r.get("env_steps")) for r in rows], float)
  evals = [r for r in rows if r.get("eval/success_rate") is not None]
  e_steps = np.array([r["env_steps"] for r in evals], float)
  members = sorted({int(k.split("/")[1]) for r in evals for k in r
                    if k.startswith("member/") and k.endswith("/eval/success_rate")})
  for i in members:  # a population run: each member thin, the median as the run's curve
    key = f"member/{i}/eval/success_rate"
    top.plot(e_steps, [100 * _num(r.get(key)) for r in evals], "-", color="tab:blue", lw=0.7,
             alpha=0.35, label="members" if i == members[0] else None)
  if evals:
    top.plot(e_steps, [100 * r["eval/success_rate"] for r in evals], "o-", color="tab:blue",
             label="learned policy" + (f" (median of {len(members)})" if members else ""))
    # Screened-out evaluations (`eval_screen`) hold only their screen's episodes: open marks.
    screened = [i for i, r in enumerate(evals) if r.get("eval/screened_out") == 1.0]
    if screened:
      top.plot(e_steps[screened], [100 * evals[i]["eval/success_rate"] for i in screened], "o",
               mfc="white", color="tab:blue",
               label=f"screen only ({int(evals[screened[0]]['eval/episodes'])} episodes)")
  top.axhline(90, color="gray", ls="--", lw=1, label="solved (90%)")
  top.set_ylim(-3, 103)
  top.set_ylabel("success rate (%)")
  top.legend(loc="lower right", fontsize=8)
  top.set_title("evaluation: deterministic policy, TASK_SPEC episodes", fontsize=9)

  for key, style, label in (("eval/final_error_median", "o-", "median"),
                            ("eval/final_error_p90", "s--", "90th percentile")):
    values = np.array([_num(r.get(key)) for r in evals], float)
    ok = np.isfinite(values) & (values > 0)
    if ok.any():
      middle.plot(e_steps[ok], values[ok], style, color="tab:purple", ms=4, label=label)
  middle.axhline(0.05, color="gray", ls="--", lw=1, label="tolerance 0.05 rad")
  middle.set_yscale("log")
  middle.set_ylabel("final error (rad)")
  middle.legend(loc="upper right", fontsize=8)

  train = np.array([_num(training_return(r)) for r in rows], float)
  ok = np.isfinite(train)
  if ok.any():
    bottom.plot(steps[ok], train[ok], color="tab:orange", lw=1.2)
  bottom.set_ylabel("training return")
  bottom.set_xlabel("env steps")
  for ax in axes[:, 0]:
    ax.grid(alpha=0.3)
  if not rows:
    top.text(0.5, 0.5, "no metrics yet", transform=top.transAxes, ha="center")
  fig.suptitle(title or "learning curve")
  _save(fig, path)


def episode(records: Mapping[str, Mapping[str, Any]], path: os.PathLike | str,
            title: str = "") -> None:
  """One episode's link angles, motor angles, spring and motor torques, one column per controller.

  Args:
    records: `{label: record}`, each record from `sea_jax.envs.evaluation.record_episode` (`time`,
      `q`, `theta`, `spring_torque`, `motor_torque` `[T + 1, 3]`, `goal` `[3]`), e.g.
      `{"learned": ..., "classical": ...}`.
    path: the PNG to write.
    title: figure title.
  """
  labels = list(records)
  rows = (("q", "link angle q (rad)"), ("theta", "motor angle θ (rad)"),
          ("spring_torque", "spring torque τ_s (Nm)"), ("motor_torque", "motor torque τ_m (Nm)"))
  fig, axes = _figure(len(rows), len(labels), figsize=(4.6 * len(labels), 8.5), dpi=100,
                      sharex=True, sharey="row")
  for c, label in enumerate(labels):
    rec = {k: np.asarray(v) for k, v in records[label].items()}
    t = rec["time"]
    for r, (key, ylabel) in enumerate(rows):
      ax = axes[r, c]
      for j in range(3):
        ax.plot(t, rec[key][:, j], color=JOINT_COLORS[j], lw=1.2,
                label=JOINTS[j] if (r, c) == (0, 0) else None)
        if key == "q" and "goal" in rec:
          ax.axhline(rec["goal"][j], color=JOINT_COLORS[j], ls=":", lw=1)
      ax.grid(alpha=0.3)
      if c == 0:
        ax.set_ylabel(ylabel)
      if r == 0:
        ax.set_title(label)
      if r == len(rows) - 1:
        ax.set_xlabel("time (s)")
  axes[0, 0].legend(loc="best", fontsize=8, title="dotted: goal", title_fontsize=7)
  fig.suptitle(title or "one evaluation episode")
  _save(fig, path)


def training_return(row: Mapping[str, Any]) -> Any:
  """The mean return of the training episodes that ended in a chunk (None where none did):
  `train/episode_reward` (DDPG) or `train/episode_sum_reward` (Brax's name: PPO, SAC)."""
  if row.get("train/episodes") == 0:
    return None
  for key in ("train/episode_reward", "train/episode_sum_reward"):
    if row.get(key) is not None:
      return row[key]
  return None


def _num(v: Any) -> float:
  return float("nan") if v is None else float(v)
