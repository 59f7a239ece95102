"""README's `make_update_fn` example runs as written, on a batch from our own dataset loader."""
import ast
import os
import textwrap

import jax
import numpy as np
import pytest

from adaptive_q import make_config, make_update_fn

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def readme_example() -> str:
  """The indented block after 'Inside other JAX code' in README.md."""
  text = open(os.path.join(REPO, "README.md")).read().split("Inside other JAX code")[1]
  lines = text.split("\n")[2:]
  end = next(i for i, line in enumerate(lines) if line and not line.startswith("    "))
  return textwrap.dedent("\n".join(lines[:end]))


def test_readme_example_runs(monkeypatch, tmp_path, capsys):
  monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path))
  scope = {}
  exec(compile(readme_example(), "README.md", "exec"), scope)
  assert int(scope["state"].steps) == 20
  assert "terminals" in scope["batch"] and "dones" not in scope["batch"]
  assert (tmp_path / "hopper_random-n5000-v0aq.hdf5").exists()
  metrics = {k: float(v) for k, v in scope["metrics"].items()}
  assert ast.literal_eval(capsys.readouterr().out) == {k: round(v, 3) for k, v in metrics.items()}
  assert all(np.isfinite(v) for v in metrics.values())
  assert float(scope["metrics"]["cql_penalty"]) > 0  # W = 1 ran the penalty


def test_batch_without_a_needed_key_names_them():
  config = make_config("hopper_random", profile="quick")
  init_fn, update_fn = make_update_fn(config)
  b = config.replay.batch_size
  batch = {"observations": np.zeros((b, 11), np.float32), "actions": np.zeros((b, 3), np.float32),
           "next_observations": np.zeros((b, 11), np.float32), "timeouts": np.zeros(b)}
  with pytest.raises(ValueError, match=r"^the batch has no 'rewards', 'dones'; an update needs "
                                       r"observations, actions, rewards, next_observations, dones "
                                       r"\('terminals', as adaptive_q.data's loaders name it, is "
                                       r"accepted for 'dones'\)$"):
    update_fn(init_fn(jax.random.PRNGKey(0)), batch, 1.0, jax.random.PRNGKey(1))
