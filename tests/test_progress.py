"""The progress bar (adaptive_q/progress.py): one monotonic env-step count, and a watcher thread
that ends with the bar and owns no device array (issue 30 item 4: the abort at exit)."""
import os
import subprocess
import sys
import threading

import jax.numpy as jnp
import pytest

from adaptive_q.progress import ProgressBar

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPRO = os.path.join(REPO, "experiments", "results", "progress_abort_2026-12-24", "repro.py")


def shown(bar) -> list:
  """Records each postfix the bar shows from now on."""
  seen = []
  bar.bar.set_postfix = lambda postfix, refresh=True: seen.append(dict(postfix))
  return seen


def test_env_steps_shown_never_go_back(capsys):
  """The loop's order (Trainer.run): iteration i+1's chunks are dispatched after its env steps
  are collected, and only then is iteration i's record (fewer env steps) reported. The bar's
  env_steps is the dispatch count; the score carries its record's own count."""
  bar = ProgressBar(total=300, t_initial=100, updates=0, env_steps=0, desc="t")
  seen = shown(bar)
  bar.dispatched(jnp.ones(2), 100, 0)  # pre-training
  for i in (1, 2):
    bar.dispatched(jnp.ones(2) * i, 100 + 100 * i, 200 * i)  # after collecting 200 * i steps
    bar.record({"env_steps": 200 * (i - 1), "normalized_score": [1.0, 3.0]})
  bar.close(True)
  steps = [p["env_steps"] for p in seen]
  assert steps == sorted(steps) and steps[-1] == 400, steps
  assert seen[-1]["phase"] == "done"
  assert seen[-1]["score"] == "2.0 (at 200 env steps)", seen[-1]


def test_close_joins_the_watcher_and_drops_pending_chunks(capsys):
  """After close() no thread of the bar is left (finished or not), whatever was dispatched."""
  before = set(threading.enumerate())
  for finished in (True, False):
    bar = ProgressBar(total=200, t_initial=100, updates=0, env_steps=0, desc="t")
    for updates in (100, 200):
      bar.dispatched({"loss": jnp.arange(4.0) * updates}, updates, 0)
    bar.close(finished)
    assert set(threading.enumerate()) <= before, threading.enumerate()


@pytest.mark.parametrize("attempt", range(3))
def test_progress_bar_does_not_abort_the_process_at_exit(attempt):
  """The reproduction of issue 30 item 4 with the project's ProgressBar: a bar driven by a
  trainer holding a compiled program and sharded arrays on 4 host devices, closed, then the
  process exits. d9295fe's bar aborted (exit 134) in 20 of 20 such runs, today's in 0 of 20
  (experiments/results/progress_abort_2026-12-24/counts_20.txt)."""
  env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
         "JAX_PLATFORMS": "cpu"}
  out = subprocess.run([sys.executable, REPRO, "bar", os.path.join(REPO, "adaptive_q",
                                                                     "progress.py")],
                       capture_output=True, text=True, timeout=300, env=env, cwd=REPO)
  assert out.returncode == 0, out.stderr[-2000:]
