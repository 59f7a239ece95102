"""Shared test setup: the CPU backend and a persistent compilation cache, for this process and
the `python -m experiments...` subprocesses the tests start (they inherit these variables).

The cache is ~/.cache/adaptive_q_jax unless JAX_COMPILATION_CACHE_DIR names another folder
(.ci/run gives it an empty one). It keeps every compiled program, however fast it compiled: each
subprocess would otherwise recompile the same few dozen small programs (about 2 s a process).
"""
import os
import sys

import pytest
from absl import flags

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/adaptive_q_jax"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# The tests run small programs for a few steps, so compiling is most of their time. XLA's CPU
# backend at optimisation level 1 compiles them faster and still runs them fast
# (tests/test_learner.py cold: 119 CPU s at the default level, 73 s at 1; level 0 runs the MJX
# parity program 125 times slower: experiments/results/test_suite_cpu_2026-12-24/
# xla_levels_3c07188.txt). Every comparison in the suite is between programs compiled alike, or
# against NumPy or Gymnasium within rounding, so the level changes no verdict.
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=1".strip()


def _forget_new_cli_flags():
  """A generator for a fixture: after its scope, the absl flags registered during it leave FLAGS,
  and the `experiments` modules imported during it leave sys.modules."""
  flags_before, modules_before = set(flags.FLAGS), set(sys.modules)
  yield
  new_flags = set(flags.FLAGS) - flags_before
  if not new_flags:
    return
  flags.FLAGS.unparse_flags()
  for name in new_flags:
    delattr(flags.FLAGS, name)
  for name in set(sys.modules) - modules_before:
    if name.startswith("experiments."):
      package, _, attr = name.rpartition(".")
      sys.modules.pop(name)
      if package in sys.modules:
        sys.modules[package].__dict__.pop(attr, None)


@pytest.fixture(autouse=True)
def _forget_cli_flags():
  """A test that imports an `experiments` command line (run, make_datasets, train_behavior) gets
  its absl flags registered on the process's one FLAGS, and several of those modules define the
  same names (--profile, --seed, --workdir). After each test, the flags it registered leave FLAGS
  and the modules that registered them leave sys.modules, so that the next test may import
  another of them in this process, in whatever order the tests run."""
  yield from _forget_new_cli_flags()


@pytest.fixture(scope="module", autouse=True)
def _forget_module_cli_flags():
  """The same after each test module, for flags a module-scoped fixture registered (autouse
  fixtures are set up before the other fixtures of their scope)."""
  yield from _forget_new_cli_flags()
