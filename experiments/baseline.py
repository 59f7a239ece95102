"""The update step of a reference commit, imported beside the current one, so that
experiments.bench (--base_algos) and experiments.profile_step (variant `base`) time old and new
in one process on one card.

`bash experiments/baseline.sh [REF] [DIR]` writes adaptive_q at REF (default d9295fe) to
DIR/adaptive_q_base (default DIR: build/baseline; every `adaptive_q` renamed `adaptive_q_base`)
and REF's full hash to DIR/REF. The package must have d9295fe's layout: the public API below.
"""
from __future__ import annotations

import dataclasses
import importlib
import os
import sys
from types import ModuleType

DEFAULT_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                           "build", "baseline")


@dataclasses.dataclass(frozen=True)
class Step:
  """One commit's public API that the bench and the profile call: `code` is "current" (this
  checkout's adaptive_q) or "base" (DIR/adaptive_q_base), `ref` the base's commit."""
  code: str
  ref: str | None
  make_config: object  # config.make_config
  make_learner: object  # agents.make_learner
  GCQLLearner: type  # agents.gcql.GCQLLearner(agent, obs_dim, act_dim, num_seeds, capacities)
  make_train_chunk: object  # loop.make_train_chunk(learner, replay_config, updates, values=)
  DeviceReplay: type  # replay.DeviceReplay
  fused_mlp: ModuleType  # kernels.fused_mlp (using_tiles, Tiles)


def _step(package: str, code: str, ref: str | None) -> Step:
  mod = lambda name: importlib.import_module(f"{package}.{name}")
  return Step(code, ref, mod("config").make_config, mod("agents").make_learner,
              mod("agents.gcql").GCQLLearner, mod("loop").make_train_chunk,
              mod("replay").DeviceReplay, mod("kernels.fused_mlp"))


def current() -> Step:
  """This checkout's adaptive_q."""
  return _step("adaptive_q", "current", None)


def base(directory: str = DEFAULT_DIR) -> Step:
  """DIR/adaptive_q_base and the commit in DIR/REF; ValueError naming the fix when it is
  missing, has another layout than d9295fe's, or another DIR's copy is already imported."""
  directory = os.path.abspath(directory)
  fix = f"run `bash experiments/baseline.sh d9295fe {directory}` (and carry build to the device)"
  try:
    with open(os.path.join(directory, "REF")) as f:
      ref = f.read().strip()
  except OSError:
    raise ValueError(f"no baseline step at {directory} (its REF file is missing): {fix}") from None
  if directory not in sys.path:
    sys.path.insert(0, directory)
  try:
    step = _step("adaptive_q_base", "base", ref)
  except (ImportError, AttributeError) as e:
    raise ValueError(f"the baseline step at {directory} (commit {ref}) lacks d9295fe's API "
                     f"({type(e).__name__}: {e}): {fix}") from None
  imported = os.path.dirname(os.path.dirname(sys.modules["adaptive_q_base"].__file__))
  if imported != directory:
    raise ValueError(f"adaptive_q_base is already imported from {imported}, not {directory}: "
                     "one baseline per process")
  return step
