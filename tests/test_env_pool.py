"""GymnasiumBackend(num_workers=W): the same arrays as the sequential backend, checkpoints that
move between them, one clear error for a dead worker, and workers that never outlive their use.

Hopper falls within tens of steps under these policies, so a few hundred steps cover many
auto-resets; the time limit is reached by restoring both backends one step short of it.
"""
import dataclasses
import gc
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from adaptive_q import envs
from adaptive_q.envs.gymnasium_backend import GymnasiumBackend
from adaptive_q.envs import EnvWorkerError
from adaptive_q.loop import UniformPolicy
from tests.test_envs import linear_params

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NUM_SEEDS = 3  # shards of 2 and 1 envs over 2 workers


@dataclasses.dataclass(frozen=True)
class NoisyLinearPolicy:
  """a = tanh(obs W_s + b_s + 0.3 noise); the noise (not in evaluation) draws from the rng."""

  def act_numpy(self, params, obs, rng, deterministic):
    x = np.einsum("snd,sda->sna", obs, params["w"]) + params["b"][:, None]
    if not deterministic:
      x = x + 0.3 * rng.standard_normal(x.shape).astype(np.float32)
    return np.tanh(x)


@pytest.fixture(scope="module")
def hopper():
  """(sequential backend, pooled backend with 2 workers, policy params for NUM_SEEDS)."""
  sequential = GymnasiumBackend("hopper")
  with GymnasiumBackend("hopper", num_workers=2) as pooled:
    yield sequential, pooled, linear_params(sequential.spec, NUM_SEEDS, seed=0)


def collect_both(backends, collectors, params, policy, num_steps):
  """Collects with both backends; asserts the transitions and episode returns are equal."""
  results = [b.collect(policy, params, c, num_steps) for b, c in zip(backends, collectors)]
  (want, _, want_info), (got, _, got_info) = results
  for k in envs.TRANSITION_KEYS:
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  assert got_info == want_info
  return want, want_info


def assert_same_state(backends, collectors):
  (want, want_meta), (got, got_meta) = (b.save_collectors(c) for b, c in zip(backends, collectors))
  assert sorted(got) == sorted(want) and got_meta == want_meta
  for k in want:
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  return want, want_meta


def test_pool_collects_and_evaluates_as_the_sequential_backend(hopper):
  sequential, pooled, params = hopper
  backends = (sequential, pooled)
  collectors = [b.init_collectors(NUM_SEEDS, 7) for b in backends]
  np.testing.assert_array_equal(collectors[0].obs, collectors[1].obs)
  ended = 0
  uniform, noisy = UniformPolicy(sequential.spec.act_dim), NoisyLinearPolicy()
  for policy, num_steps in ((uniform, 100), (noisy, 150), (noisy, 150)):  # episodes continue
    tr, info = collect_both(backends, collectors, params, policy, num_steps)
    ended += sum(map(len, info["episode_returns"]))
  assert ended >= 3 * NUM_SEEDS
  arrays, meta = assert_same_state(backends, collectors)
  # One step short of the time limit: the next step truncates (where the hopper does not fall).
  meta = {**meta, "elapsed_steps": [999] * NUM_SEEDS}
  for b, c in zip(backends, collectors):
    b.restore_collectors(c, arrays, meta, "test")
  tr, _ = collect_both(backends, collectors, params, noisy, 20)
  assert tr["timeouts"][:, 0].sum() >= 1 and tr["timeouts"][:, 1:].sum() == 0
  assert_same_state(backends, collectors)
  for num_episodes, seed in ((3, 5), (2, 6)):  # 9 and then 6 evaluation envs over the workers
    want = sequential.evaluate(noisy, params, num_episodes, seed)
    np.testing.assert_array_equal(pooled.evaluate(noisy, params, num_episodes, seed), want)


def test_a_pool_checkpoint_restores_into_a_fresh_pool(hopper, tmp_path):
  """save -> checkpoint files -> restore into another pool (3 workers: another sharding) ->
  collect gives what the uninterrupted sequential run collects."""
  from adaptive_q.checkpoint import Checkpointer, collector_arrays, restore_collectors
  sequential, pooled, params = hopper
  policy = NoisyLinearPolicy()
  reference = sequential.init_collectors(NUM_SEEDS, 11)
  sequential.collect(policy, params, reference, 120)
  want, _, want_info = sequential.collect(policy, params, reference, 120)
  collectors = pooled.init_collectors(NUM_SEEDS, 11)
  pooled.collect(policy, params, collectors, 120)
  arrays, meta = collector_arrays(pooled, collectors)
  Checkpointer(str(tmp_path)).save(1, arrays, {"collectors": meta})
  saved = Checkpointer(str(tmp_path)).load(1)
  with GymnasiumBackend("hopper", num_workers=3) as fresh:
    template = fresh.init_collectors(NUM_SEEDS, 0)  # other seeds: the state comes from the file
    restored = restore_collectors(fresh, template, saved.arrays, saved.meta["collectors"], "test")
    got, _, got_info = fresh.collect(policy, params, restored, 120)
  for k in envs.TRANSITION_KEYS:
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  assert got_info == want_info


def test_a_pool_that_only_evaluates_keeps_each_runs_collectors_here(hopper):
  """pool_collection=False (what the runner builds for --env_workers): the collectors are
  LocalEnvs of this process, so two sets (two runs of a pack) coexist and collect what the
  sequential backend collects, while evaluation goes through the workers with the same returns."""
  from adaptive_q.envs.local_envs import LocalEnvs
  from adaptive_q.envs.pool import PooledEnvs
  sequential, _, params = hopper
  policy = NoisyLinearPolicy()
  with GymnasiumBackend("hopper", num_workers=2, pool_collection=False) as evaluating:
    runs = [evaluating.init_collectors(NUM_SEEDS, seed) for seed in (3, 4)]
    assert all(isinstance(c.envs, LocalEnvs) for c in runs)
    for seed, collectors in zip((3, 4), runs):
      reference = sequential.init_collectors(NUM_SEEDS, seed)
      collect_both((sequential, evaluating), (reference, collectors), params, policy, 150)
    want = sequential.evaluate(policy, params, 3, 5)
    np.testing.assert_array_equal(evaluating.evaluate(policy, params, 3, 5), want)
    assert isinstance(evaluating._eval_envs, PooledEnvs)


def test_replaced_collectors_and_bad_worker_counts_are_refused(hopper):
  _, pooled, params = hopper
  old = pooled.init_collectors(NUM_SEEDS, 0)
  pooled.init_collectors(NUM_SEEDS, 1)
  with pytest.raises(EnvWorkerError, match="replaced by a later reset"):
    pooled.collect(NoisyLinearPolicy(), params, old, 1)
  with pytest.raises(ValueError, match="num_workers=-1 must be >= 0"):
    GymnasiumBackend("hopper", num_workers=-1)
  with pytest.raises(ValueError, match=r"worker_timeout_s=0 must be > 0 \(seconds\)"):
    GymnasiumBackend("hopper", num_workers=2, worker_timeout_s=0)


def alive(pid: int) -> bool:
  """Whether process `pid` exists and is not a zombie."""
  try:
    with open(f"/proc/{pid}/stat") as f:
      return f.read().rsplit(")", 1)[1].split()[0] != "Z"
  except (FileNotFoundError, ProcessLookupError):  # gone before the open, or during the read
    return False


def wait_gone(pids, timeout=300.0) -> list[int]:
  """Waits for the pids to exit; those still alive after `timeout` seconds (a safety net for a
  regression: exiting takes well under a second)."""
  deadline = time.time() + timeout
  while time.time() < deadline and any(map(alive, pids)):
    time.sleep(0.05)
  return [p for p in pids if alive(p)]


def test_a_dead_worker_is_one_clear_error():
  params = linear_params(envs.ENV_SPECS["hopper"], 2, seed=0)
  with GymnasiumBackend("hopper", num_workers=2) as backend:
    collectors = backend.init_collectors(2, 0)
    victim = backend._pool.procs[1]
    os.kill(victim.pid, signal.SIGKILL)
    victim.join(5)
    with pytest.raises(EnvWorkerError) as e:
      backend.collect(NoisyLinearPolicy(), params, collectors, 5)
    assert str(e.value) == (f"env worker 1 (pid {victim.pid}) died (exit code -9), and its envs "
                            "with it; make a new backend (a run resumes from its checkpoint)")
    with pytest.raises(EnvWorkerError, match="died"):  # the pool stays unusable
      backend.evaluate(NoisyLinearPolicy(), params, 1, 0)
  assert wait_gone([p.pid for p in backend._pool.procs]) == []


def test_workers_exit_on_close_garbage_collection_and_eof():
  params = linear_params(envs.ENV_SPECS["hopper"], 2, seed=0)
  closed, collected, orphaned = (GymnasiumBackend("hopper", num_workers=2) for _ in range(3))
  pids = {name: [p.pid for p in b._pool.procs]
          for name, b in (("close", closed), ("gc", collected), ("eof", orphaned))}
  collectors = closed.init_collectors(2, 0)
  os.kill(pids["close"][0], signal.SIGINT)  # a Ctrl-C reaches the workers too: they ignore it
  closed.collect(NoisyLinearPolicy(), params, collectors, 5)
  closed.close()
  closed.close()  # idempotent
  with pytest.raises(EnvWorkerError, match="closed"):
    closed.collect(NoisyLinearPolicy(), params, collectors, 1)
  del collected
  gc.collect()
  for conn in orphaned._pool.conns:  # what the parent's death does to the workers' pipes
    conn.close()
  assert {name: wait_gone(p) for name, p in pids.items()} == {"close": [], "gc": [], "eof": []}


def test_a_stopped_worker_is_one_clear_error():
  """A SIGSTOPped worker never answers: the exchange gives up after the backend's
  worker_timeout_s (injected small; the default is REPLY_TIMEOUT_S) with one line naming the
  worker, the pool stays unusable, and close() kills the stopped worker instead of waiting."""
  backend = GymnasiumBackend("hopper", num_workers=2, worker_timeout_s=0.5)
  victim = backend._pool.procs[0]  # the first one waited on: no healthy reply is timed
  os.kill(victim.pid, signal.SIGSTOP)
  want = (f"env worker 0 (pid {victim.pid}) sent no reply within 0.5 s (stopped, e.g. by SIGSTOP, "
          "or hung), so its envs cannot continue; make a new backend (a run resumes from its "
          "checkpoint)")
  with pytest.raises(EnvWorkerError) as e:
    backend.init_collectors(2, 0)
  assert str(e.value) == want
  with pytest.raises(EnvWorkerError) as e:
    backend.evaluate(NoisyLinearPolicy(), linear_params(backend.spec, 2, seed=0), 1, 0)
  assert str(e.value) == want
  backend.close()
  assert victim.exitcode == -signal.SIGKILL
  assert wait_gone([p.pid for p in backend._pool.procs]) == []


# Any weakref.finalize made before multiprocessing.util is imported (here a TemporaryDirectory's)
# puts multiprocessing's exit handler, which SIGTERMs daemonic children and joins them without a
# timeout, before weakref's at interpreter exit: a pool shut down by weakref's hook deadlocked
# there, as its workers ignore SIGTERM.
#
# A terminal's Ctrl-C reaches a process whose SIGINT is Python's default handler. A process
# started with SIGINT ignored (pytest run as a background job of a non-interactive shell, `cmd &`,
# and so its xdist workers and their children) keeps it ignored, as Python installs its handler
# only over SIG_DFL: the parent restores the handler a terminal's process has.
PARENT = """
import signal, tempfile, time
signal.signal(signal.SIGINT, signal.default_int_handler)
scratch = tempfile.TemporaryDirectory()
from adaptive_q.envs.gymnasium_backend import GymnasiumBackend
backend = GymnasiumBackend("hopper", num_workers=2)
backend.init_collectors(2, 0)
print(*[p.pid for p in backend._pool.procs], flush=True)
time.sleep(600)
"""


def test_workers_exit_when_the_parent_is_interrupted():
  """Ctrl-C: SIGINT to the whole process group. The workers ignore it; the parent's
  KeyboardInterrupt ends it, and its exit handlers close the pool. (A parent that dies at once,
  e.g. of SIGTERM, closes the workers' pipes: the EOF case above.) The test waits for the exit
  itself; the timeout is only a safety net for a deadlock (exiting takes about a second)."""
  env = {**os.environ, "PYTHONPATH": REPO, "JAX_PLATFORMS": "cpu"}
  parent = subprocess.Popen([sys.executable, "-c", PARENT], cwd=REPO, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
  workers = [int(pid) for pid in parent.stdout.readline().split()]
  assert len(workers) == 2 and all(map(alive, workers)), parent.stderr.read()
  os.killpg(parent.pid, signal.SIGINT)
  try:
    _, err = parent.communicate(timeout=300)
  finally:
    if parent.poll() is None:
      os.killpg(parent.pid, signal.SIGKILL)
  assert parent.returncode == -signal.SIGINT and "KeyboardInterrupt" in err, err
  assert wait_gone(workers) == []
