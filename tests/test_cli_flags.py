"""Command lines that define the same absl flag names can be imported by tests of one process, one
after another (tests/conftest.py forgets a test's flags after it): make_datasets and run both
define --profile, train_behavior and run both --seed and --workdir."""
from absl import flags


def _owner(name):
  return next(module for module, defined in flags.FLAGS.flags_by_module_dict().items()
              if any(f.name == name for f in defined))


def test_make_datasets_defines_profile():
  from experiments import make_datasets  # pylint: disable=unused-import
  assert _owner("profile") == "experiments.make_datasets"


def test_then_run_defines_profile():
  from experiments import run  # pylint: disable=unused-import
  assert _owner("profile") == "experiments.run" and _owner("workdir") == "experiments.run"


def test_then_train_behavior_defines_seed_and_workdir():
  from experiments import train_behavior  # pylint: disable=unused-import
  assert _owner("seed") == "experiments.train_behavior" and "profile" not in flags.FLAGS
