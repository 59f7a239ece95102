"""Each bad input gets an error that names the problem and the fix (BUILD.md, "Reliability")."""
import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from adaptive_q import runner
from adaptive_q.checkpoint import Checkpointer, CheckpointError
from adaptive_q.config import make_config
from adaptive_q.data import (DatasetError, d4rl_to_minari, generate_random, load_d4rl, write_d4rl,
                             write_minari)
from adaptive_q.records import RunRecords, WorkdirError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QUICK = {"schedule": dict(t_initial=100, t_online=100, t_offline=100, online_steps=100,
                          updates_per_call=50, eval_episodes=1),
         "replay": dict(online_capacity=150, t_start=50)}


@pytest.fixture(scope="module")
def hopper_arrays():
  return generate_random("hopper", 300, seed=0)


def run(tmp_path, dataset, **kwargs):
  config = make_config("hopper_random", "gcql", "quick", overrides=QUICK)
  return runner.run(config, str(tmp_path / "run"), env_backend="gymnasium", dataset_path=dataset,
                    progress=False, **kwargs)


def refused(tmp_path, dataset, match):
  """run() raises DatasetError matching `match` and leaves nothing behind: not even the workdir
  it created (no config.json, metrics.jsonl, checkpoints/, .lock ...)."""
  with pytest.raises(DatasetError, match=match):
    run(tmp_path, dataset)
  assert not (tmp_path / "run").exists(), sorted(p.name for p in (tmp_path / "run").iterdir())


def write_raw(path, arrays):
  """An HDF5 file written without write_d4rl's validation."""
  with h5py.File(path, "w") as f:
    for k, v in arrays.items():
      f.create_dataset(k, data=v)
  return str(path)


def test_off2on_table_smaller_than_the_data_is_refused_before_writing(tmp_path, hopper_arrays):
  """--off2on_max_rows below dataset + online rows: refused once the dataset is loaded, before
  config.json or anything else is written (the table's 10 blocks of 32 hold 320 positions)."""
  path = write_d4rl(tmp_path / "x.hdf5", hopper_arrays)
  rows = len(load_d4rl(str(path))["rewards"])
  config = make_config("hopper_random", "off2on", "quick",
                       overrides={**QUICK, "agent": {"rule": {"max_rows": 300}}})
  with pytest.raises(ValueError, match=rf"^dataset \({rows} rows\) plus online rows \(100\) "
                                       rf"exceed off2on_max_rows=300; raise it to at least "
                                       rf"{rows + 100}$"):
    runner.run(config, str(tmp_path / "run"), env_backend="gymnasium", dataset_path=str(path),
               progress=False)
  assert not (tmp_path / "run").exists()


def test_hdf5_without_a_required_key(tmp_path, hopper_arrays):
  path = write_raw(tmp_path / "x.hdf5", {k: v for k, v in hopper_arrays.items() if k != "actions"})
  with pytest.raises(DatasetError, match="is missing key 'actions' .*; regenerate it with"):
    run(tmp_path, path)


def test_dataset_of_another_env(tmp_path):
  path = write_d4rl(tmp_path / "walker.hdf5", generate_random("walker2d", 300, seed=0))
  with pytest.raises(DatasetError, match="'observations' has obs_dim=17 but obs_dim=11 was "
                                         r"expected \(the dataset of another env\?\)"):
    run(tmp_path, str(path))


def test_wrong_action_dim(tmp_path, hopper_arrays):
  arrays = dict(hopper_arrays, actions=np.zeros((300, 6), np.float32))
  path = write_raw(tmp_path / "x.hdf5", arrays)
  with pytest.raises(DatasetError, match="'actions' has act_dim=6 but act_dim=3 was expected"):
    run(tmp_path, path)


def test_nan_in_data(tmp_path, hopper_arrays):
  rewards = hopper_arrays["rewards"].copy()
  rewards[7] = np.nan
  path = write_raw(tmp_path / "x.hdf5", dict(hopper_arrays, rewards=rewards))
  with pytest.raises(DatasetError, match=r"key 'rewards' contains 1 NaN/Inf values \(first at row "
                                         r"7\); the file is corrupt"):
    run(tmp_path, path)


@pytest.mark.parametrize("case", ["one row", "only time-limit rows"])
def test_dataset_without_usable_transitions(tmp_path, hopper_arrays, case):
  if case == "one row":
    arrays, rows = {k: v[:1] for k, v in hopper_arrays.items()}, 1
  else:
    arrays, rows = dict(hopper_arrays, timeouts=np.ones(300, bool)), 300
  refused(tmp_path, write_raw(tmp_path / "x.hdf5", arrays),
          rf"x.hdf5 has {rows} rows but 0 usable transitions \(in mode='d4rl' the last row and "
          r"time-limit rows are dropped\); regenerate it with")


def test_truncated_hdf5(tmp_path, hopper_arrays):
  whole = write_d4rl(tmp_path / "whole.hdf5", hopper_arrays).read_bytes()
  half = tmp_path / "half.hdf5"
  half.write_bytes(whole[:len(whole) // 2])
  refused(tmp_path, str(half), r"half.hdf5 cannot be read \(.*\) \(truncated download or wrong "
                               r"file\?\); regenerate it with")


def test_corrupt_chunk_in_a_key_that_is_read(tmp_path, hopper_arrays):
  path = write_d4rl(tmp_path / "x.hdf5", hopper_arrays)
  with h5py.File(path, "r") as f:
    chunk = f["actions"].id.get_chunk_info(0)
  with open(path, "r+b") as f:
    f.seek(chunk.byte_offset)
    f.write(b"\xff" * 16)  # the start of the gzip stream
  refused(tmp_path, str(path), r"x.hdf5 cannot be read \(.*\) \(truncated download or wrong "
                               r"file\?\)")


def test_minari_dataset_of_another_env(tmp_path):
  episodes = d4rl_to_minari(generate_random("walker2d", 300, seed=0))
  folder = write_minari(tmp_path / "minari", "walker2d-random-v0", episodes, "Walker2d-v5").parent
  refused(tmp_path, str(folder), "'observations' has obs_dim=17 but obs_dim=11 was expected "
                                 r"\(the dataset of another env\?\)")


def test_not_an_hdf5_file(tmp_path):
  path = tmp_path / "x.hdf5"
  path.write_bytes(b"\x00garbage" * 100)
  with pytest.raises(DatasetError, match=r"is not an HDF5 file \(truncated download or wrong "
                                         r"file\?\)"):
    run(tmp_path, str(path))


def test_damaged_checkpoints(tmp_path):
  checkpoints = Checkpointer(str(tmp_path / "checkpoints"))
  path = checkpoints.save(3, {"a": np.arange(1000.0)}, {"records": []})
  arrays, meta = f"{path}/arrays.npz", f"{path}/meta.json"
  data = open(arrays, "rb").read()
  open(arrays, "wb").write(data[:-100])
  with pytest.raises(CheckpointError, match=r"arrays.npz is truncated or damaged: \d+ bytes, \d+ "
                                            "were written"):
    checkpoints.load(3)
  open(arrays, "wb").write(data[:500] + bytes([data[500] ^ 1]) + data[501:])
  with pytest.raises(CheckpointError, match="arrays.npz is corrupt: its sha256 differs"):
    checkpoints.load(3)
  good = json.load(open(meta))
  json.dump({**good, "format_version": 99}, open(meta, "w"))
  with pytest.raises(CheckpointError, match="has checkpoint format version 99, but this "
                                            "adaptive_q reads version 1; resume it with the "
                                            "adaptive_q commit"):
    checkpoints.load(3)
  open(meta, "w").write('{"format_version": 1, "iter')
  with pytest.raises(CheckpointError, match="meta.json is corrupt"):
    checkpoints.load(3)
  os.remove(meta)
  with pytest.raises(CheckpointError, match=r"has no meta.json \(an incomplete or damaged"):
    checkpoints.load(3)


def test_unknown_config_or_algo():
  with pytest.raises(ValueError, match="unknown task 'hopper_nope'; choose one of: hopper_random"):
    make_config("hopper_nope")
  with pytest.raises(ValueError, match="unknown algo 'nope'; choose one of: gcql, cql"):
    make_config("hopper_random", "nope")


def cli(*args, env=None):
  return subprocess.run([sys.executable, "-m", "experiments.run", "--config=hopper_random",
                         "--profile=quick", *args], cwd=REPO, capture_output=True, text=True,
                        timeout=120, env=env)


ABSL_HINT = ["Pass --helpshort or --helpfull to see help on flags."]


@pytest.mark.parametrize("flag, line, rest", [
    ("--algo=nope", "FATAL Flags parsing error: flag --algo=nope: value should be one of <gcql|cql",
     ABSL_HINT),
    ("--checkpoint_every=0", "FATAL Flags parsing error: flag --checkpoint_every=0: 0 is not a "
                             "positive integer", ABSL_HINT),
    ("--eval_episodes=0", "invalid config: eval_episodes=0 must be >= 1", []),
    ("--seed=-1", "invalid config: seed=-1 must be >= 0", []),
    ("--t_initial=-100", "invalid config: t_initial=-100 must be >= 0", []),
    ("--init_temperature=0", "invalid config: init_temperature=0.0 must be > 0", []),
    ("--init_temperature=inf", "invalid config: init_temperature=inf must be finite", []),
    ("--cql_alpha=nan", "invalid config: cql_alpha=nan must be finite", []),
    ("--cql_alpha=-1", "invalid config: cql_alpha=-1.0 must be >= 0 (0 turns the penalty off)", []),
    ("--hidden_dims=abc", "--hidden_dims=abc: expected comma-separated integers, e.g. "
                          "--hidden_dims=256,256", []),
])
def test_out_of_range_flags(flag, line, rest):
  """One line naming the flag (absl's own errors add its hint), no usage text, exit status 1."""
  out = cli(flag)
  lines = out.stderr.strip().splitlines()
  assert out.returncode == 1 and lines[0].startswith(line) and lines[1:] == rest, out.stderr[-2000:]


@pytest.mark.parametrize("flags, line", [
    (["--t_online=0"], "t_online=0 must be >= 1"),
    (["--t_online=-200"], "t_online=-200 must be >= 1"),
    (["--t_online=0", "--random_steps=-1"],
     "t_online=0 must be >= 1; random_steps=-1 must be >= 0"),
    (["--t_online=400"], "online_steps=600 must be a multiple of t_online=400"),
    (["--random_steps=100"], "random_steps=100 must be a multiple of t_online=200"),
    (["--updates_per_call=0"], "updates_per_call=0 must be >= 1"),
    (["--updates_per_call=-100"], "updates_per_call=-100 must be >= 1"),
    (["--online_steps=-200"], "online_steps=-200 must be >= 0"),
    (["--t_offline=-1"], "t_offline=-1 must be >= 0"),
    (["--online_capacity=0"], "online_capacity=0 must be >= 1"),
    (["--online_capacity=100"], "t_online=200 exceeds online_capacity=100: one chunk would "
                                "overwrite itself; raise online_capacity or lower t_online"),
    (["--online_capacity=0", "--t_online=0"], "online_capacity=0 must be >= 1; t_online=0 must "
                                              "be >= 1"),
    (["--batch_size=0"], "batch_size=0 must be >= 1"),
    (["--offline_capacity=0"], "offline_capacity=0 must be >= 1"),
    (["--t_start=-1"], "t_start=-1 must be >= 0"),
    (["--online_prob=-0.5"], "online_prob=-0.5 must be in [0, 1]"),
    (["--num_critics=0"], "num_critics=0 must be >= 1"),
])
def test_degenerate_schedule_and_replay_values(flags, line):
  """Validation is order-proof: a value that breaks another check's premise (t_online=0 under
  `random_steps % t_online`) is named alone, in one line, exit status 1; every bad value is
  named."""
  out = cli(*flags)
  assert (out.returncode, out.stderr) == (1, f"invalid config: {line}\n"), out.stderr[-2000:]


def test_cli_error_is_one_line_without_backend_noise(tmp_path, hopper_arrays):
  """A real run's refusal, with JAX free to probe its platforms (no JAX_PLATFORMS): stderr is
  the error alone (no "Unable to initialize backend 'tpu'"), stdout has no "Failed to import
  warp"."""
  path = write_raw(tmp_path / "x.hdf5", {k: v[:1] for k, v in hopper_arrays.items()})
  env = {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}
  out = cli(f"--dataset_path={path}", f"--workdir={tmp_path / 'run'}", "--noprogress", env=env)
  assert out.returncode == 1 and out.stdout == "", out.stdout
  assert out.stderr == (f"DatasetError: {path} has 1 rows but 0 usable transitions (in "
                        "mode='d4rl' the last row and time-limit rows are dropped); regenerate it "
                        "with `python -m experiments.make_datasets --task=<task>` (or re-download "
                        "the D4RL file).\n")


@pytest.mark.parametrize("paths, times", [(["a.hdf5"], "once"), (["a", "b", "c"], "3 times")])
def test_dataset_path_count_is_counted_in_words(paths, times):
  out = cli("--config=hopper_random,hopper_medium", *[f"--dataset_path={p}" for p in paths])
  assert (out.returncode, out.stderr) == (1, (
      f"--dataset_path is given {times} for 2 tasks (--config=hopper_random,hopper_medium); give "
      "it once per task, in their order ('' for a task's own dataset)\n")), out.stderr[-2000:]


def test_pallas_on_a_cpu_says_it_runs_the_interpreter(tmp_path, hopper_arrays):
  """One line before the run starts (here refused by its dataset, to stay quick)."""
  path = write_raw(tmp_path / "x.hdf5", {k: v[:1] for k, v in hopper_arrays.items()})
  out = cli("--cql_kernel=pallas", f"--dataset_path={path}", f"--workdir={tmp_path / 'run'}",
            "--noprogress")
  lines = out.stderr.splitlines()
  assert out.returncode == 1 and len(lines) == 2 and lines[1].startswith("DatasetError: "), lines
  assert lines[0] == ("note: --cql_kernel=pallas on a CPU runs the Pallas interpreter (slow: the "
                      "fused kernels are a GPU's); --cql_kernel=xla is the fast path here")


def test_a_d4rl_file_named_hdf_is_read_as_d4rl(tmp_path, hopper_arrays):
  """Any file is a D4RL file (x.hdf, no suffix); a folder or a dataset id is Minari."""
  whole = write_d4rl(tmp_path / "x.hdf5", hopper_arrays)
  want = load_d4rl(str(whole))
  for name in ("x.hdf", "x_no_suffix"):
    (tmp_path / name).write_bytes(whole.read_bytes())
    config = make_config("hopper_random", "gcql", "quick", overrides=QUICK)
    got, path = runner.load_dataset(config, str(tmp_path / name), "d4rl")
    assert path == str(tmp_path / name)
    for k in want:
      np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  assert runner.dataset_format(str(tmp_path / "missing.hdf")) == "d4rl"
  assert runner.dataset_format(str(tmp_path)) == "minari"
  assert runner.dataset_format("adaptive_q/hopper/random-v0") == "minari"


def test_run_arguments_are_checked_before_any_work(tmp_path):
  config = make_config("hopper_random", "gcql", "quick", overrides=QUICK)
  with pytest.raises(ValueError, match="checkpoint_every=0 must be >= 1"):
    runner.run(config, str(tmp_path / "run"), checkpoint_every=0)
  with pytest.raises(ValueError, match="env_backend='cuda' must be one of auto, gymnasium, mjx"):
    runner.run(config, str(tmp_path / "run"), env_backend="cuda")
  with pytest.raises(ValueError, match="env_workers=2 must be 0, or > 0 with the gymnasium env "
                                       "backend"):
    runner.run(config, str(tmp_path / "run"), env_backend="mjx", env_workers=2)
  assert not (tmp_path / "run").exists()


@pytest.fixture
def read_only_dir(tmp_path):
  """A folder nobody can write: chmod 555, and immutable when running as root."""
  path = tmp_path / "ro"
  path.mkdir()
  path.chmod(0o555)
  immutable = os.geteuid() == 0
  if immutable and subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode:
    pytest.skip("running as root without chattr: cannot make a read-only folder")
  yield path
  if immutable:
    subprocess.run(["chattr", "-i", str(path)], check=True)
  path.chmod(0o755)


def test_read_only_workdir(read_only_dir, tmp_path):
  with pytest.raises(WorkdirError, match=f"workdir {read_only_dir} is not writable .*; pass a "
                                         "writable --workdir"):
    RunRecords(str(read_only_dir))
  with pytest.raises(WorkdirError, match=f"workdir {read_only_dir}/run is not writable"):
    run(read_only_dir, "unused.hdf5")  # refused before the dataset is looked at
  (tmp_path / "file").write_text("")
  with pytest.raises(WorkdirError, match="is not writable .*pass a writable --workdir"):
    RunRecords(str(tmp_path / "file" / "run"))


def test_unwritable_checkpoint_folder(read_only_dir):
  with pytest.raises(CheckpointError, match=f"cannot write checkpoint {read_only_dir}/iter_000002 "
                                            r"\(.+\); no earlier checkpoint exists"):
    Checkpointer(str(read_only_dir)).save(2, {"a": np.zeros(3)}, {})


def test_workdir_in_use_by_another_run(tmp_path):
  records = RunRecords(str(tmp_path))
  with records.lock():
    with pytest.raises(WorkdirError, match=f"is in use by another run \\(pid {os.getpid()}\\)"):
      RunRecords(str(tmp_path)).lock()
  RunRecords(str(tmp_path)).lock().close()  # free again once the holder let go


def test_a_refused_run_keeps_a_workdir_it_did_not_create(tmp_path):
  """Releasing the lock removes .lock, and the workdir only when this run created it."""
  (tmp_path / "mine").mkdir()
  (tmp_path / "mine" / "notes.txt").write_text("kept\n")
  for name in ("mine", "fresh"):
    RunRecords(str(tmp_path / name)).lock().close()
  assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
  assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


def test_a_lock_removed_by_its_holder_is_not_taken(tmp_path):
  """A .lock opened just before its holder removed it and let go is no lock (records._same_file):
  flock on it succeeds, but the run takes the file the path names now."""
  from adaptive_q import records
  first = RunRecords(str(tmp_path)).lock()
  stale = open(tmp_path / ".lock")
  first.close()
  (tmp_path / ".lock").write_text("")  # the next run's new file
  assert not records._same_file(stale, str(tmp_path / ".lock"))
  assert records._same_file(open(tmp_path / ".lock"), str(tmp_path / ".lock"))
  stale.close()
