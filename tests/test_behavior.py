"""Tests of adaptive_q.data.behavior and the behaviour-policy paths of the registry (fast)."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl import app

from adaptive_q import data
from adaptive_q.data import behavior, generate, registry
from adaptive_q.networks import TanhGaussianActor
from tests import in_process

OBS_DIM, ACT_DIM = 11, 3  # hopper


@pytest.fixture(scope="module")
def actor_and_params():
  actor = TanhGaussianActor((32, 32), ACT_DIM)
  params = actor.init(jax.random.PRNGKey(3), OBS_DIM)
  return actor, jax.device_get(params)


@pytest.fixture
def shipped(tmp_path, actor_and_params):
  """A policy dir holding hopper_medium written by save_policy."""
  _, params = actor_and_params
  behavior.save_policy("hopper", "medium", params, {"env_steps": 1234, "eval_return_mean": 1.5,
                                                    "command": "test"}, tmp_path)
  return tmp_path


def test_policy_round_trip_matches_jax_actor(shipped, actor_and_params):
  actor, params = actor_and_params
  policy = behavior.load_policy("hopper", "medium", shipped)
  assert policy.metadata["env_steps"] == 1234 and policy.actor.act_dim == ACT_DIM
  np.testing.assert_array_equal(np.load(shipped / "hopper_medium.npz")["Dense_0/kernel"],
                                params["Dense_0"]["kernel"])
  obs = np.random.default_rng(0).normal(size=(64, OBS_DIM)).astype(np.float32) * 2
  np.testing.assert_allclose(policy.actor.mode(obs), np.asarray(actor.mode(params, obs)),
                             rtol=1e-5, atol=1e-6)
  key = jax.random.PRNGKey(7)
  a_jax, lp_jax = actor.sample(params, jnp.asarray(obs), key)
  eps = np.asarray(jax.random.normal(key, (64, ACT_DIM)))  # the noise actor.sample draws
  a_np, lp_np = policy.actor.sample_with_noise(obs, eps)
  np.testing.assert_allclose(a_np, np.asarray(a_jax), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(lp_np, np.asarray(lp_jax), rtol=1e-4, atol=1e-3)
  # The flat npz layout loads back into the Flax layout the JAX actor applies.
  nested = behavior.unflatten_params(dict(np.load(shipped / "hopper_medium.npz")))
  np.testing.assert_array_equal(np.asarray(actor.mode(nested, obs)), np.asarray(actor.mode(params, obs)))


def test_log_prob_policy_is_act_numpy(actor_and_params):
  """The collector wrapper returns exactly act_numpy's actions (same noise and arithmetic)."""
  actor, params = actor_and_params
  stacked = jax.tree.map(lambda x: np.stack([x, x * 0.5]), params)
  obs = np.random.default_rng(1).normal(size=(2, 50, OBS_DIM)).astype(np.float32)
  wrapped = behavior.LogProbPolicy(actor)
  a_ref = actor.act_numpy(stacked, obs, np.random.default_rng(9), False)
  a_rec = wrapped.act_numpy(stacked, obs, np.random.default_rng(9), False)
  np.testing.assert_array_equal(a_rec, a_ref)
  for s in range(2):
    one = behavior.NumpyActor.from_params(jax.tree.map(lambda x: x[s], stacked))
    ok = np.abs(a_rec[s]).max(-1) < 0.99  # atanh is well conditioned there
    np.testing.assert_allclose(wrapped.log_probs[0][s][ok], one.log_prob(obs[s], a_rec[s])[ok],
                               rtol=1e-3, atol=5e-3)


def test_policy_dataset_keys_dtypes_and_log_probs(shipped):
  policy = behavior.load_policy("hopper", "medium", shipped)
  arrays = generate.generate_policy_dataset("hopper", policy.act_fn(), 300, seed=0, num_envs=4)
  for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
            "infos/qpos", "infos/qvel", "infos/action_log_probs"):
    assert k in arrays and len(arrays[k]) == 300, k
  assert arrays["observations"].shape == (300, OBS_DIM) and arrays["actions"].shape == (300, ACT_DIM)
  assert arrays["terminals"].dtype == bool and arrays["timeouts"].dtype == bool
  assert all(arrays[k].dtype == np.float32 for k in ("observations", "actions", "rewards",
                                                     "infos/action_log_probs"))
  assert arrays["terminals"].any()  # an init-scale hopper policy falls within 300 steps
  np.testing.assert_array_equal(  # obs are the state before the step
      behavior.observation_from_state("hopper", arrays["infos/qpos"], arrays["infos/qvel"]),
      arrays["observations"])
  # log_probs are the policy's density of the stored actions (NumPy float64 reference),
  # where atanh is well conditioned.
  ref = policy.actor.log_prob(arrays["observations"], arrays["actions"])
  ok = np.abs(arrays["actions"]).max(1) < 0.99
  assert ok.mean() > 0.3
  np.testing.assert_allclose(arrays["infos/action_log_probs"][ok], ref[ok], rtol=1e-3, atol=5e-3)
  # The file is a valid D4RL file.
  data.validate(arrays, "generated", OBS_DIM, ACT_DIM)


def test_replay_buffer_round_trip(tmp_path, shipped):
  policy = behavior.load_policy("hopper", "medium", shipped)
  arrays = generate.generate_policy_dataset("hopper", policy.act_fn(), 500, seed=1, num_envs=2)
  # A collector buffer: next_observations chain within episodes, a timeout, a trailing part.
  arrays["timeouts"][120] = True
  arrays["next_observations"][:-1] = np.where(
      ((arrays["terminals"] | arrays["timeouts"])[:-1])[:, None],
      arrays["next_observations"][:-1], arrays["observations"][1:])
  path = behavior.write_replay_buffer(tmp_path / "b.hdf5", "hopper", arrays, {"seed": 5})
  back = behavior.read_replay_buffer(path)
  assert back["metadata/seed"] == 5
  for k, v in arrays.items():
    np.testing.assert_array_equal(back[k], v, err_msg=k)
  with pytest.raises(ValueError, match="cannot be stored compactly"):
    bad = dict(arrays, next_observations=arrays["next_observations"] + 1)
    behavior.write_replay_buffer(tmp_path / "bad.hdf5", "hopper", bad, {})


def test_registry_errors_name_the_command(monkeypatch, tmp_path):
  monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path / "data"))
  monkeypatch.setenv("ADAPTIVE_Q_POLICY_DIR", str(tmp_path / "none"))
  for task, cmd in (("hopper_medium", "train_behavior --env=hopper`"),
                    ("walker2d_expert", "train_behavior --env=walker2d --expert`"),
                    ("walker2d_medium_replay", "train_behavior --env=walker2d`"),
                    ("halfcheetah_medium_expert", "train_behavior --env=halfcheetah`")):
    with pytest.raises(data.DatasetError, match="behaviour policies") as e:
      data.get_dataset(task, progress=False)
    assert cmd in str(e.value) and "make_datasets --task=" in str(e.value), str(e.value)
  with pytest.raises(data.DatasetError, match="fixed size"):
    data.get_dataset("hopper_medium_replay", num_transitions=10)


def test_registry_sha_mismatch(monkeypatch, tmp_path, shipped):
  meta = json.loads((shipped / "hopper_medium.json").read_text())
  meta["params_sha256"] = "0" * 64
  (shipped / "hopper_medium.json").write_text(json.dumps(meta))
  with pytest.raises(data.DatasetError, match="does not match the sha256"):
    behavior.load_policy("hopper", "medium", shipped)


def test_registry_builds_policy_kinds(monkeypatch, tmp_path, shipped, actor_and_params):
  """medium from the policy, expert (same policy copied), medium_expert stitched, and
  medium_replay from a buffer; all small."""
  _, params = actor_and_params
  behavior.save_policy("hopper", "expert", params, {"env_steps": 9}, shipped)
  buf = generate.generate_policy_dataset("hopper", behavior.load_policy("hopper", "medium", shipped)
                                         .act_fn(), 400, seed=2, num_envs=1)
  behavior.write_replay_buffer(behavior.replay_path("hopper", shipped), "hopper", buf, {"seed": 0})
  monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path / "data"))
  monkeypatch.setenv("ADAPTIVE_Q_POLICY_DIR", str(shipped))
  med = data.get_dataset("hopper_medium", num_transitions=250, progress=False)
  raw = data.read_d4rl(med)
  assert data.num_rows(med) == 250 and raw["metadata/behaviour_env_steps"] == 1234
  assert raw["metadata/seed"] == registry.GENERATION_SEED + 1
  me = data.get_dataset("hopper_medium_expert", num_transitions=250, progress=False)
  ends = np.flatnonzero(raw["terminals"] | raw["timeouts"])
  assert data.num_rows(me) == ends[-1] + 1 + 250
  mr = data.get_dataset("hopper_medium_replay", progress=False)
  np.testing.assert_array_equal(data.read_d4rl(mr)["actions"], buf["actions"])
  assert data.load_task("hopper_medium_replay")["observations"].shape[1] == OBS_DIM


def test_behaviour_config_is_sac():
  from experiments.train_behavior import behaviour_config
  c = behaviour_config("walker2d", 3, 50_000)
  assert (c.agent.num_critics, c.agent.num_target_critics) == (2, 2)
  assert c.agent.actor_lr == c.agent.critic_lr == c.agent.alpha_lr == 3e-4
  assert c.replay.online_prob == 0.0 and c.replay.weight_offline == 0.0
  assert c.replay.offline_capacity >= 50_000
  s = c.schedule
  assert (s.t_initial, s.t_online, s.t_offline, s.online_steps) == (0, 1000, 1000, 50_000)


def test_recording_backend_keeps_d4rl_buffer(tmp_path, actor_and_params):
  """What train_behavior dumps as medium-replay: D4RL keys, state before each step, log probs
  of the collected actions, next_observations chained inside episodes; storable compactly."""
  from adaptive_q import envs
  from experiments.train_behavior import RecordingBackend
  actor, params = actor_and_params
  stacked = jax.tree.map(lambda x: x[None], params)
  backend = RecordingBackend(envs.make("hopper"))
  collectors = backend.init_collectors(1, seed=0)
  for _ in range(2):
    transitions, collectors, _ = backend.collect(actor, stacked, collectors, 150)
  buf = backend.buffer()
  assert len(buf["rewards"]) == 300 and buf["terminals"].dtype == bool
  assert buf["terminals"].any()
  np.testing.assert_array_equal(buf["actions"][150:], transitions["actions"][0])
  np.testing.assert_array_equal(
      behavior.observation_from_state("hopper", buf["infos/qpos"], buf["infos/qvel"]),
      buf["observations"])
  ok = np.abs(buf["actions"]).max(1) < 0.99
  ref = behavior.NumpyActor.from_params(params).log_prob(buf["observations"], buf["actions"])
  np.testing.assert_allclose(buf["infos/action_log_probs"][ok], ref[ok], rtol=1e-3, atol=5e-3)
  back = behavior.read_replay_buffer(
      behavior.write_replay_buffer(tmp_path / "r.hdf5", "hopper", buf, {}))
  for k, v in buf.items():
    np.testing.assert_array_equal(back[k], v, err_msg=k)


def _behavior_main(d, *args):
  """experiments.train_behavior in this process on a hopper run in folder `d` with `args` -> its
  exit status (2 is "medium target not reached"). The tests check what the run writes, its exit
  status and its app.UsageError messages, not absl's handling of them, so the command need not
  be a process of its own."""
  return in_process.main("train_behavior", "--env=hopper", "--eval_every=1000",
                         "--eval_episodes=2", "--hidden_dims=32,32", f"--policy_dir={d}/pol",
                         f"--workdir={d}/wd", f"--checkpoint_dir={d}/ck", *args)


def _train_behavior(tmp_path, name, rule, fraction):
  d = tmp_path / name
  rc = _behavior_main(d, "--max_steps=1000", f"--medium_rule={rule}",
                      f"--medium_fraction={fraction}")
  path = d / "pol" / "hopper_medium.json"
  return rc, (json.load(open(path)) if path.exists() else None)


def test_medium_rule_tests_the_return_it_names(tmp_path):
  """The medium snapshot is taken when the named evaluation (stochastic: the data-collecting
  policy) reaches the target, and not when only the other one does."""
  rc, meta = _train_behavior(tmp_path, "any", "deterministic", 1e-6)  # any return passes
  assert rc == 0 and meta["medium_rule"] == "deterministic"
  det, sto = meta["eval_return_mean"], meta["stochastic_eval_return_mean"]
  assert det != sto
  ref = data.reference_scores("hopper")[1]
  between = (det + sto) / 2 / ref  # a target only the higher of the two reaches
  lower = "stochastic" if sto < det else "deterministic"
  rc, meta = _train_behavior(tmp_path, "lower", lower, between)
  assert rc == 2 and meta is None  # "medium target ... not reached", exit status 2
  higher = "deterministic" if lower == "stochastic" else "stochastic"
  rc, meta = _train_behavior(tmp_path, "higher", higher, between)
  assert rc == 0 and meta["medium_rule"] == higher
  assert max(det, sto) >= meta["target_return"] > min(det, sto)
  summary = lambda name: json.load(open(tmp_path / name / "wd" / "summary.json"))
  assert summary("higher")["reached"] == {"medium": True}  # on the return the rule tested
  assert summary("lower")["reached"] == {"medium": False} and summary("lower")["saved"] == []


def test_summary_reached_is_the_target_not_the_snapshot(tmp_path):
  """summary.json's `reached` says whether each saved snapshot's tested return (the
  deterministic one for expert) is at least its target, `saved` which snapshots were saved:
  a run whose expert snapshot is below the expert target saves it without reaching it."""
  summary = lambda d: json.load(open(d / "wd" / "summary.json"))
  below = tmp_path / "below"  # any return is medium; an untrained net is no expert
  assert _behavior_main(below, "--max_steps=1000", "--expert", "--medium_fraction=1e-6") == 0
  s, expert = summary(below), json.load(open(below / "pol" / "hopper_expert.json"))
  assert expert["eval_return_mean"] < expert["target_return"] == s["targets"]["expert"]
  assert s["reached"] == {"medium": True, "expert": False}
  assert s["saved"] == ["medium", "expert"]
  above = tmp_path / "above"
  assert _behavior_main(above, "--max_steps=1000", "--expert", "--medium_fraction=1e-6",
                        "--expert_fraction=1e-6") == 0
  assert summary(above)["reached"] == {"medium": True, "expert": True}


def test_behaviour_run_resumes_from_the_trainers_checkpoint(tmp_path, capsys):
  """A behaviour run stopped at its budget and resumed with a larger one (--resume --max_steps)
  records what one run records: Trainer.run's checkpoint holds the trainer, the recorded buffer
  and the snapshot rule's state. A fresh start over checkpoints, and the pickle checkpoint of
  before issue 17, are refused naming the fix."""
  records = lambda d: [{k: v for k, v in r.items() if k not in ("wall_time", "sec_per_10k_steps")}
                       for r in map(json.loads, open(d / "wd" / "metrics.jsonl"))]
  behavior_cli = lambda d, *args: _behavior_main(d, "--medium_fraction=0.9", *args)
  assert behavior_cli(tmp_path / "one", "--max_steps=2000") == 2  # target not reached
  split = tmp_path / "split"
  assert behavior_cli(split, "--max_steps=1000") == 2
  assert [p.name for p in (split / "ck").iterdir()] == ["iter_000001"]
  with pytest.raises(app.UsageError, match="holds checkpoints of a behaviour run; pass --resume"):
    behavior_cli(split, "--max_steps=1000")
  capsys.readouterr()
  assert behavior_cli(split, "--max_steps=2000", "--resume") == 2
  assert "resumed from" in capsys.readouterr().out
  assert records(split) == records(tmp_path / "one") and len(records(split)) == 2
  old = tmp_path / "old"
  (old / "ck").mkdir(parents=True)
  (old / "ck" / "checkpoint.pkl").write_bytes(b"")
  with pytest.raises(app.UsageError, match="checkpoint.pkl is the pickle checkpoint of "
                     "train_behavior before issue 17, which this version does not read; resume "
                     "it with the commit"):
    behavior_cli(old, "--max_steps=1000", "--resume")


def test_rebuilding_from_the_shipped_policy_gives_the_same_file(monkeypatch, tmp_path):
  """A dataset rebuilt from a shipped policy on a fresh machine is the same file, byte for byte
  (what lets us ship policies instead of 1M-row datasets)."""
  import hashlib
  digests = []
  for name in ("first", "second"):
    monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path / name))
    path = registry.get_dataset("hopper_medium", num_transitions=1500, progress=False)
    assert path.parent == tmp_path / name and path.stat().st_size > 0
    digests.append(hashlib.sha256(path.read_bytes()).hexdigest())
  assert digests[0] == digests[1]


def test_snapshots_record_the_commit_their_process_started_with(monkeypatch, tmp_path):
  """A behaviour run trains for hours while HEAD may move: its config.json and every policy it
  saves name the commit read once at its start, not HEAD at the snapshot."""
  from adaptive_q import runner
  heads = iter(["a" * 40, "b" * 40, "c" * 40])  # each later read of HEAD sees a new commit
  monkeypatch.setattr(runner, "git_commit", lambda *a: next(heads))
  d = tmp_path / "run"
  assert _behavior_main(d, "--max_steps=1000", "--medium_fraction=1e-6") == 0
  config = json.load(open(d / "wd" / "config.json"))
  policy = json.load(open(d / "pol" / "hopper_medium.json"))
  assert config["commit"] == policy["commit"] == "a" * 40
