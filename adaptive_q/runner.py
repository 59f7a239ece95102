"""Wires a Config to its dataset, environment, Trainer and records: one call runs an experiment."""
from __future__ import annotations

import os
import platform
import subprocess
import time
from typing import Optional

import jax
import numpy as np

from adaptive_q import config as config_lib
from adaptive_q import data, envs
from adaptive_q.loop import Trainer
from adaptive_q.records import RunRecords, summarize


def default_backend() -> str:
  return "mjx" if jax.default_backend() != "cpu" else "gymnasium"


def load_dataset(config: config_lib.Config, path: Optional[str], mode: str, progress: bool = True):
  """(dataset dict, path): ours for the task (built on first use), or a D4RL / Minari file."""
  spec = envs.ENV_SPECS[config.env_name]
  path = str(path or data.get_dataset(config.task, progress=progress))
  if os.path.isdir(path) or not path.endswith((".hdf5", ".h5")):
    dataset = data.load_minari(path)
  else:
    dataset = data.load_d4rl(path, mode=mode, obs_dim=spec.obs_dim, act_dim=spec.act_dim)
  return dataset, path


def _git_commit() -> str:
  try:
    here = os.path.dirname(os.path.abspath(__file__))
    return subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True,
                          text=True, timeout=10).stdout.strip() or "unknown"
  except (OSError, subprocess.SubprocessError):
    return "unknown"


def run(config: config_lib.Config, workdir: str, profile: str = "paper", env_backend: str = "auto",
        dataset_path: Optional[str] = None, dataset_mode: str = "d4rl", precision: str = "default",
        overwrite: bool = False, progress: bool = True) -> dict:
  """Runs Algorithm 1 for `config` and writes config.json, metrics.jsonl and summary.json."""
  if precision != "default":
    jax.config.update("jax_default_matmul_precision", precision)
  records = RunRecords(workdir, overwrite=overwrite)
  dataset, path = load_dataset(config, dataset_path, dataset_mode, progress)
  backend = default_backend() if env_backend == "auto" else env_backend
  env = envs.make(config.env_name, backend=backend)
  records.write_config({
      "config": config_lib.to_dict(config), "profile": profile, "env_backend": backend,
      "dataset": {"path": os.path.abspath(path), "mode": dataset_mode, "rows": int(len(dataset["rewards"])),
                  "sha256": data.dataset_checksum(path) if os.path.isfile(path) else None},
      "precision": precision, "commit": _git_commit(),
      "devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
      "host": platform.node(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
  records.start_metrics()
  trainer = Trainer(config, env, dataset, lambda r: data.normalized_score(config.env_name, r))
  bar = None
  if progress:
    from tqdm import tqdm
    bar = tqdm(total=trainer.num_iterations + 1, desc=f"{config.task} {config.algo}", unit="eval")

  def report(record):
    records.append(record)
    if bar is not None:
      bar.update(1)
      bar.set_postfix(score=f"{np.mean(record['normalized_score']):.1f}", steps=record["env_steps"])

  trainer.run(report)
  if bar is not None:
    bar.close()
  summary = summarize(records.read_metrics())
  records.write_summary(summary)
  return summary
