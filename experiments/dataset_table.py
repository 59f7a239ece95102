"""Writes experiments/results/datasets.md: statistics of every built dataset next to D4RL's.

  python -m experiments.dataset_table                 # the files already in data_dir()
  python -m experiments.dataset_table --build         # build the missing buildable ones first

Per dataset: rows, complete episodes, mean/min/max episode return, D4RL-normalized mean return,
and the behaviour snapshot it came from; then D4RL's own figures where a primary source or the
generation recipe fixes them (blank where unknown; notes/formats_envs.md §1.5-1.6).
"""
from __future__ import annotations

import os
import time

import numpy as np
from absl import app, flags

from adaptive_q import data
from adaptive_q.data import registry

_OUT = flags.DEFINE_string("out", os.path.join("experiments", "results", "datasets.md"),
                           "Markdown file to write.")
_BUILD = flags.DEFINE_bool("build", False, "Build missing datasets whose artifacts exist.")
_TASKS = flags.DEFINE_list("tasks", None, "Tasks to include (default: all 15).")

# D4RL's figures that the generation code fixes (collect_data.py --num_data=1000000, truncated;
# stitch_dataset.py: medium up to its last episode end + 1M expert, capped at 2M) and episode
# counts from the TFDS catalog, which are v0 files (tensorflow.org/datasets/catalog/
# d4rl_mujoco_{hopper,halfcheetah,walker2d}). Nothing else is filled in: unknown stays blank.
D4RL_ROWS = {"random": "1,000,000", "medium": "1,000,000", "expert": "1,000,000",
             "medium_expert": "<= 2,000,000", "medium_replay": ""}
D4RL_V0_EPISODES = {"hopper_expert": "1,029", "hopper_medium": "3,064",
                    "hopper_medium_expert": "2,277", "halfcheetah_expert": "1,002",
                    "halfcheetah_medium": "1,002", "walker2d_expert": "1,628",
                    "walker2d_medium": "5,315"}


BEHAVIOUR_KEYS = ("behaviour_env_steps", "behaviour_eval_return_mean")
EXPERT_SHORT = 0.9  # an expert snapshot below this fraction of D4RL's reference is called out


def _metadata(path) -> dict:
  """The file's `metadata/` entries that say which behaviour snapshot made it."""
  return {k.split("/", 1)[1]: v for k, v in
          data.read_d4rl(path, keys=[f"metadata/{k}" for k in BEHAVIOUR_KEYS]).items()}


def _behaviour(task: str, path) -> str:
  """Where the data came from, from the file's own metadata."""
  kind = data.TASKS[task][1]
  m = _metadata(path)
  if kind == "random":
    return "uniform actions"
  if kind == "medium_expert":
    return "medium, then expert"
  steps = m.get("behaviour_env_steps")
  if steps is None:
    return ""
  if kind == "medium_replay":
    return f"SAC replay buffer, first {int(steps) // 1000}K steps"
  return (f"SAC at {int(steps) // 1000}K steps (eval return "
          f"{float(m.get('behaviour_eval_return_mean', float('nan'))):.0f})")


def stats(task: str, path) -> dict:
  arrays = data.read_d4rl(path, keys=("rewards", "terminals", "timeouts"))
  env, _ = data.TASKS[task]
  returns = data.episode_returns(arrays)
  row = {"task": task, "rows": len(arrays["rewards"]), "episodes": len(returns),
         "terminals": int(np.sum(arrays["terminals"] != 0)),
         "sha256": data.dataset_checksum(path)[:12]}
  if len(returns):
    row.update(mean=returns.mean(), min=returns.min(), max=returns.max(),
               normalized=float(data.normalized_score(env, returns.mean())))
  return row


def render(rows: list[dict], missing: list[str]) -> str:
  fmt = lambda v: "" if v is None else (f"{v:,.1f}" if isinstance(v, float) else f"{v:,}")
  lines = [
      "# Datasets",
      "",
      f"Built with `python -m experiments.dataset_table` on {time.strftime('%Y-%m-%d')}, from "
      f"the files in `{str(registry.data_dir()).replace(os.path.expanduser('~'), '~')}` "
      "(`<env>_<kind>-v0aq.hdf5`: Gymnasium v5 envs, "
      "D4RL layout). Returns are of complete episodes (a trailing partial episode is left "
      "out); *norm.* is D4RL's normalized score of the mean return (REF_MIN/REF_MAX of "
      "`d4rl/infos.py`, measured in the v2 envs, so approximate here). Behaviour policies: "
      "`adaptive_q/data/policies/`, made by `experiments/train_behavior.py` "
      "(run logs in `experiments/results/behavior/`).",
      "",
      "| task | rows | episodes | terminals | return mean | min | max | norm. | behaviour | "
      "D4RL rows | D4RL v0 episodes |",
      "|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|",
  ]
  for r in rows:
    kind = data.TASKS[r["task"]][1]
    lines.append("| " + " | ".join([
        r["task"], fmt(r["rows"]), fmt(r["episodes"]), fmt(r["terminals"]), fmt(r.get("mean")),
        fmt(r.get("min")), fmt(r.get("max")), fmt(r.get("normalized")), r["behaviour"],
        D4RL_ROWS[kind], D4RL_V0_EPISODES.get(r["task"], "")]) + " |")
  lines += [
      "",
      "D4RL columns: *rows* is fixed by D4RL's generation code (`collect_data.py "
      "--num_data=1000000`, truncated; `stitch_dataset.py --maxlen=2000000`); medium-replay "
      "sizes depend on the SAC run and are left blank (the commonly quoted v2 figures were "
      "not verified, notes/formats_envs.md §1.6). *v0 episodes* are the TFDS catalog's "
      "counts for the v0 files. D4RL publishes no per-dataset return statistics that we "
      "checked, so those columns have no D4RL counterpart.",
  ]
  lines += _expert_text(rows)
  if missing:
    lines += ["", "Not built (artifact missing or not generated yet): " + ", ".join(missing) + "."]
  return "\n".join(lines) + "\n"


def _expert_text(rows: list[dict]) -> list[str]:
  """A paragraph on the expert rows: where their policies came from and each one's deterministic
  evaluation against D4RL's reference return (REF_MAX_SCORE), calling out the envs whose expert
  stopped well below it (their expert and medium_expert rows are weaker than D4RL's)."""
  experts = [(data.TASKS[r["task"]][0], r["behaviour_return"]) for r in rows
             if data.TASKS[r["task"]][1] == "expert" and r.get("behaviour_return") is not None]
  if not experts:
    return []
  scores = []
  short = []
  for env, ret in experts:
    ref = data.reference_scores(env)[1]
    scores.append(f"{env} {ret:,.0f} of {ref:,.0f} ({100 * ret / ref:.0f} %)")
    if ret < EXPERT_SHORT * ref:
      short.append(env)
  text = ("Expert rows: 1M steps of the stochastic actions of the env's shipped `<env>_expert` "
          "snapshot, the best deterministic evaluation of a SAC run from scratch that stops at "
          "D4RL's reference return or at its budget of 1M env steps (`python -m "
          "experiments.train_behavior --env=<env> --expert`; run logs "
          "`experiments/results/behavior/<env>_expert_s0/`); a medium_expert row is the medium "
          "file up to its last complete episode, then the expert file. The snapshot's "
          "deterministic return against D4RL's reference: " + ", ".join(scores) + ".")
  if short:
    text += (f" {' and '.join(short)}'s expert stopped below the reference at the 1M-step "
             f"budget (D4RL's expert was trained further), so {'its' if len(short) == 1 else 'their'}"
             f" expert and medium_expert rows are weaker than D4RL's.")
  return ["", text]


def main(argv):
  del argv
  tasks = _TASKS.value or list(data.TASKS)
  rows, missing = [], []
  for task in tasks:
    path = registry.dataset_path(task)
    if not path.exists() and _BUILD.value:
      try:
        data.get_dataset(task)
      except data.DatasetError as e:
        print(f"{task}: {e}")
    if not path.exists():
      missing.append(task)
      continue
    row = stats(task, path)
    row["behaviour"] = _behaviour(task, path)
    ret = _metadata(path).get("behaviour_eval_return_mean")
    row["behaviour_return"] = None if ret is None else float(ret)
    rows.append(row)
    print(f"{task}: {row['rows']} rows, {row['episodes']} episodes, "
          f"mean {row.get('mean', float('nan')):.1f}", flush=True)
  os.makedirs(os.path.dirname(_OUT.value) or ".", exist_ok=True)
  with open(_OUT.value, "w") as f:
    f.write(render(rows, missing))
  print(f"wrote {_OUT.value}")


if __name__ == "__main__":
  app.run(main)
