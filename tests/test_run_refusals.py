"""experiments.run's refusals of values that passed validation and failed later, or did not do
what they say (issue 32 E8, E14, E15): one line naming the flag and the fix, before JAX
compiles anything or the workdir is written. Command lines run in the test's process."""
import pytest

from adaptive_q import runner
from adaptive_q.config import check_packable, make_config
from tests import in_process

INT32 = "must be <= 2147483647 (the device's counters and buffer indices are int32)"


def run_cli(capsys, *args):
  """(exit status, stderr) of `experiments.run --config=hopper_random --profile=quick ARGS`."""
  rc = in_process.main("run", "--config=hopper_random", "--profile=quick", *args)
  return rc, capsys.readouterr().err


@pytest.mark.parametrize("flag, line", [
    ("--offline_capacity=10000000000", f"invalid config: offline_capacity=10000000000 {INT32}"),
    ("--online_steps=400000000000", f"invalid config: online_steps=400000000000 {INT32}"),
    ("--batch_size=2147483648", f"invalid config: batch_size=2147483648 {INT32}"),
    ("--cql_num_actions=100000000000", f"invalid config: cql_num_actions=100000000000 {INT32}"),
    ("--seed=18446744073709551615", f"invalid config: seed=18446744073709551615 {INT32}"),
    ("--hidden_dims=1000000,1000000",
     "invalid config: the run needs about 9.21e+04 GB of device memory per seed (hidden_dims="
     "[1000000, 1000000], num_critics=5, batch_size=64, cql_num_actions=4, offline_capacity="
     "3000000, online_capacity=1000), above the largest device's 141 GB: lower them"),
    ("--t_start=600", "invalid config: t_start=600 is not below online_steps=600: the online "
                      "buffer (online_prob=0.5) would never be sampled; lower t_start, or set "
                      "online_prob=0"),
    ("--random_steps=600", "invalid config: random_steps=600 is not below online_steps=600: no "
                           "iteration would train online; lower random_steps below online_steps"),
    ("--hidden_dims=", "invalid config: hidden_dims=[] must be one or more widths, all >= 1 "
                       "(e.g. 256,256)"),
    ("--max_minutes=nan", "--max_minutes=nan must be a finite number of minutes; leave it out "
                          "for no limit"),
    ("--variant=a:gcql:online_prob=0.1:online_prob=0.2",
     "--variant=a:gcql:online_prob=0.1:online_prob=0.2 sets online_prob more than once; give it "
     "once"),
])
def test_refused_in_one_line(capsys, tmp_path, flag, line):
  rc, err = run_cli(capsys, flag, f"--workdir={tmp_path / 'run'}")
  assert (rc, err) == (1, line + "\n")
  assert not (tmp_path / "run").exists()


def test_t_start_is_free_where_the_online_buffer_is_not_sampled():
  """p = 0 (gcql_wo) never samples the online buffer: T_s is moot there, not refused."""
  make_config("hopper_random", "gcql_wo", "quick", overrides={"replay": {"t_start": 600}})


def test_packability_errors_name_the_variants(capsys, tmp_path):
  """The variant names (with their algo), and no stray agent.rule entry for the learner that has
  no section of its own (E15)."""
  rc, err = run_cli(capsys, "--variant=mine:gcql", "--variant=base:cql",
                    f"--workdir={tmp_path / '{variant}'}")
  assert rc == 1 and err.startswith("hopper_random base (cql) cannot share a program with "
                                    "hopper_random mine (gcql): they differ in agent.learner: "
                                    "'gcql' vs 'cql'; "), err
  assert "agent.rule:" not in err and err.count("\n") == 1, err


def test_a_global_flag_over_a_variants_preset_gets_a_note(capsys, tmp_path):
  """--online_prob=0.3 replaces gcql_wo's preset p = 0: one note for that variant (gcql's preset
  leaves p alone, and a variant that sets it itself keeps its own)."""
  rc, err = run_cli(capsys, "--variant=g:gcql", "--variant=wo:gcql_wo",
                    "--variant=wo2:gcql_wo:online_prob=0.0", "--online_prob=0.3",
                    "--max_minutes=inf")
  assert rc == 1
  assert err.splitlines()[0] == ("note: --online_prob=0.3 replaces the preset online_prob=0.0 of "
                                 "variant wo (gcql_wo); to set it for some variants only, give "
                                 "it in their --variant specs"), err
  assert err.count("note:") == 1 and len(err.splitlines()) == 1 + 1, err  # then the refusal


def test_pack_runs_record_variant_names():
  configs = [make_config("hopper_random", a, "quick") for a in ("gcql", "gcql", "gcql_wo")]
  check_packable(configs, ["g", "p3", "wo"])
  pack = runner._pack_info(configs, ["g", "p3", "wo"])
  assert [r["variant"] for r in pack[1]["pack"]["runs"]] == ["g", "p3", "wo"]
  assert [r["algo"] for r in pack[1]["pack"]["runs"]] == ["gcql", "gcql", "gcql_wo"]
  assert pack[1]["pack"]["learners"] == [1, 2]
