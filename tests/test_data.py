"""Tests of adaptive_q.data: D4RL loading/writing, Minari round trip, generation, registry."""
import hashlib
import json
import shutil

import gymnasium as gym
import h5py
import numpy as np
import pytest

from adaptive_q import data
from adaptive_q.data import d4rl as d4rl_lib
from adaptive_q.data import registry, scores


def qlearning_loop(dataset, max_episode_steps=1000):
  """A literal copy of `d4rl.qlearning_dataset`'s loop (terminate_on_end=False)."""
  n = dataset["rewards"].shape[0]
  obs_, next_obs_, action_, reward_, done_ = [], [], [], [], []
  use_timeouts = "timeouts" in dataset
  episode_step = 0
  for i in range(n - 1):
    obs = dataset["observations"][i].astype(np.float32)
    new_obs = dataset["observations"][i + 1].astype(np.float32)
    action = dataset["actions"][i].astype(np.float32)
    reward = dataset["rewards"][i].astype(np.float32)
    done_bool = bool(dataset["terminals"][i])
    if use_timeouts:
      final_timestep = dataset["timeouts"][i]
    else:
      final_timestep = episode_step == max_episode_steps - 1
    if final_timestep:
      episode_step = 0
      continue
    if done_bool or final_timestep:
      episode_step = 0
    obs_.append(obs)
    next_obs_.append(new_obs)
    action_.append(action)
    reward_.append(reward)
    done_.append(done_bool)
    episode_step += 1
  return {"observations": np.array(obs_), "actions": np.array(action_),
          "next_observations": np.array(next_obs_), "rewards": np.array(reward_),
          "terminals": np.array(done_)}


def assert_same_as_loop(loaded, expected):
  assert set(loaded) == set(expected)
  for k in expected:
    np.testing.assert_array_equal(loaded[k], expected[k].astype(np.float32), err_msg=k)
    assert loaded[k].dtype == np.float32, k


def tiny_arrays(last_flag="timeouts"):
  """12 rows, obs_dim 3, act_dim 2: episodes 0-3 (terminal), 4-6 (timeout), 7-9 (terminal),
  10-11 (ends with `last_flag`). Stored next_observations differ from observations[i+1]."""
  n = 12
  i = np.arange(n, dtype=np.float32)
  terminals = np.zeros(n, bool)
  timeouts = np.zeros(n, bool)
  terminals[[3, 9]] = True
  timeouts[6] = True
  {"timeouts": timeouts, "terminals": terminals}[last_flag][11] = True
  return {
    "observations": np.stack([i, i + 0.5, -i], 1),
    "next_observations": np.stack([i + 100, i + 100.5, -i - 100], 1),
    "actions": np.stack([i / 10, -i / 10], 1),
    "rewards": i * 2,
    "terminals": terminals,
    "timeouts": timeouts,
  }


def write_raw(path, arrays):
  """Writes arrays as they are (no validation), to build broken files."""
  with h5py.File(path, "w") as f:
    for k, v in arrays.items():
      f.create_dataset(k, data=v)
  return path


@pytest.mark.parametrize("last_flag", ["timeouts", "terminals"])
def test_d4rl_mode_matches_loop_and_hand_counts(tmp_path, last_flag):
  arrays = tiny_arrays(last_flag)
  path = write_raw(tmp_path / "tiny.hdf5", arrays)
  loaded = data.load_d4rl(path, obs_dim=3, act_dim=2)
  assert_same_as_loop(loaded, qlearning_loop(arrays))
  kept = [0, 1, 2, 3, 4, 5, 7, 8, 9, 10]  # row 6 is a timeout, row 11 is the last row
  assert len(loaded["rewards"]) == 10
  np.testing.assert_array_equal(loaded["observations"][:, 0], kept)
  np.testing.assert_array_equal(loaded["next_observations"][:, 0], np.array(kept) + 1)
  np.testing.assert_array_equal(loaded["rewards"], np.array(kept) * 2)
  np.testing.assert_array_equal(loaded["terminals"], [0, 0, 0, 1, 0, 0, 0, 0, 1, 0])


def test_exact_mode_keeps_timeouts_with_stored_next_obs(tmp_path):
  arrays = tiny_arrays()
  loaded = data.load_d4rl(write_raw(tmp_path / "tiny.hdf5", arrays), mode="exact")
  assert len(loaded["rewards"]) == 12
  np.testing.assert_array_equal(loaded["next_observations"], arrays["next_observations"])
  np.testing.assert_array_equal(loaded["terminals"], arrays["terminals"].astype(np.float32))
  assert loaded["terminals"][6] == 0 and loaded["terminals"][11] == 0  # timeout rows


def random_file_arrays(rng, n, with_timeouts):
  terminals = rng.random(n) < 0.002
  arrays = {"observations": rng.normal(size=(n, 2)), "actions": rng.normal(size=(n, 1)),
            "rewards": rng.normal(size=n), "terminals": terminals}
  if with_timeouts:
    arrays["timeouts"] = (rng.random(n) < 0.003) & ~terminals
  return arrays


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("with_timeouts", [True, False])
def test_vectorized_matches_loop_on_random_files(seed, with_timeouts):
  arrays = random_file_arrays(np.random.default_rng(seed), 4500, with_timeouts)
  assert_same_as_loop(data.qlearning_transitions(arrays), qlearning_loop(arrays))


def test_step_counter_fallback_edge_cases():
  n = 4000
  terminals = np.zeros(n, bool)
  terminals[[999, 1500, 1501]] = True  # 999 lands on the counter's final row
  arrays = {"observations": np.arange(n, dtype=np.float64)[:, None], "actions": np.zeros((n, 1)),
            "rewards": np.ones(n), "terminals": terminals}
  assert_same_as_loop(data.qlearning_transitions(arrays), qlearning_loop(arrays))
  final = d4rl_lib.step_counter_timeouts(terminals[:n - 1])
  # 999 (on the grid), then after the kept terminal at 1501 the counter restarts at 1.
  np.testing.assert_array_equal(np.flatnonzero(final), [999, 1501 + 999, 1501 + 1999])


@pytest.mark.parametrize("mutate, match", [
  (lambda a: a.pop("terminals"), "missing key 'terminals'"),
  (lambda a: a.update(actions=a["actions"][:-1]), "'actions' has 11 rows but 'rewards' has 12"),
  (lambda a: a.update(timeouts=a["timeouts"][:-2]), "'timeouts' has 10 rows"),
  (lambda a: a["rewards"].__setitem__(4, np.nan), "'rewards' contains 1 NaN/Inf values .*row 4"),
  (lambda a: a["observations"].__setitem__((2, 1), np.inf), "'observations' contains 1 NaN/Inf"),
  (lambda a: a.update(observations=a["observations"][:, :2]), "obs_dim=2 but obs_dim=3"),
  (lambda a: a.update(actions=a["actions"][:, :1]), "act_dim=1 but act_dim=2"),
  (lambda a: a.update(observations=a["observations"][:, 0]), "'observations' must be 2-D"),
])
def test_validation_errors_name_the_problem(tmp_path, mutate, match):
  arrays = tiny_arrays()
  mutate(arrays)
  path = write_raw(tmp_path / "bad.hdf5", arrays)
  with pytest.raises(data.DatasetError, match=match) as e:
    data.load_d4rl(path, obs_dim=3, act_dim=2)
  assert str(path) in str(e.value) and "make_datasets" in str(e.value)


def test_file_errors(tmp_path):
  with pytest.raises(data.DatasetError, match="does not exist"):
    data.load_d4rl(tmp_path / "nope.hdf5")
  with pytest.raises(data.DatasetError, match="is not a file"):
    data.load_d4rl(tmp_path)
  (tmp_path / "text.hdf5").write_text("not hdf5")
  with pytest.raises(data.DatasetError, match="is not an HDF5 file"):
    data.load_d4rl(tmp_path / "text.hdf5")
  arrays = tiny_arrays()
  del arrays["next_observations"]
  path = write_raw(tmp_path / "v0.hdf5", arrays)
  with pytest.raises(data.DatasetError, match="no 'next_observations' key.*mode='exact'"):
    data.load_d4rl(path, mode="exact")
  with pytest.raises(data.DatasetError, match="Unknown mode"):
    data.load_d4rl(path, mode="nope")


def test_write_d4rl_layout(tmp_path):
  arrays = tiny_arrays()
  arrays.update({"infos/qpos": np.zeros((12, 4)), "infos/qvel": np.ones((12, 4)),
                 "infos/action_log_probs": np.full(12, -1.5)})
  arrays["terminals"] = arrays["terminals"].astype(np.float32)  # stored as bool regardless
  meta = {"algorithm": "SAC", "iteration": np.int32(7),
          "policy": {"fc0": {"weight": np.ones((2, 3))}}}
  path = data.write_d4rl(tmp_path / "sub" / "out.hdf5", arrays, meta)
  assert sorted(p.name for p in path.parent.iterdir()) == ["out.hdf5"]  # no temp file left
  with h5py.File(path, "r") as f:
    for k in ("observations", "next_observations", "actions", "rewards", "infos/qpos",
              "infos/qvel", "infos/action_log_probs"):
      assert f[k].dtype == np.float32 and f[k].shape == np.shape(arrays[k]), k
      assert f[k].compression == "gzip", k
    assert f["terminals"].dtype == bool and f["timeouts"].dtype == bool
    np.testing.assert_array_equal(f["terminals"][:], arrays["terminals"] != 0)
    assert f["metadata/algorithm"][()] == b"SAC"
    assert f["metadata/iteration"][()] == 7
    assert f["metadata/policy/fc0/weight"].shape == (2, 3)
  raw = data.read_d4rl(path)
  assert raw["metadata/algorithm"] == b"SAC"
  assert_same_as_loop(data.load_d4rl(path), qlearning_loop(raw))


def test_write_d4rl_refuses_bad_arrays(tmp_path):
  arrays = tiny_arrays()
  arrays["actions"][3, 0] = np.nan
  with pytest.raises(data.DatasetError, match="'actions' contains 1 NaN"):
    data.write_d4rl(tmp_path / "out.hdf5", arrays)
  assert list(tmp_path.iterdir()) == []


def test_checksum(tmp_path):
  path = data.write_d4rl(tmp_path / "a.hdf5", tiny_arrays())
  digest = data.dataset_checksum(path, chunk_bytes=100)
  assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
  arrays = tiny_arrays()
  arrays["rewards"][0] += 1
  assert data.dataset_checksum(data.write_d4rl(path, arrays)) != digest


def test_normalized_score_endpoints():
  for env in ("hopper", "walker2d", "halfcheetah"):
    lo, hi = scores.reference_scores(env)
    np.testing.assert_allclose(data.normalized_score(env, [lo, hi]), [0.0, 100.0], atol=1e-9)
  assert data.normalized_score("hopper", np.zeros((2, 3))).shape == (2, 3)
  with pytest.raises(ValueError, match="valid envs"):
    data.normalized_score("ant", 1.0)


# ---------------------------------------------------------------- generation

@pytest.fixture(scope="module")
def hopper():
  return data.generate_random("hopper", 3000, seed=1)


@pytest.fixture(scope="module")
def cheetah():
  return data.generate_random("halfcheetah", 3000, seed=2)


def episode_slices(arrays):
  """(start, stop) of complete episodes, by a plain loop over rows."""
  out, start = [], 0
  for i in range(len(arrays["rewards"])):
    if arrays["terminals"][i] or arrays["timeouts"][i]:
      out.append((start, i + 1))
      start = i + 1
  return out, start


def test_generated_layout(hopper):
  n = 3000
  shapes = {"observations": (n, 11), "next_observations": (n, 11), "actions": (n, 3),
            "rewards": (n,), "terminals": (n,), "timeouts": (n,), "infos/qpos": (n, 6),
            "infos/qvel": (n, 6), "infos/action_log_probs": (n,)}
  assert {k: v.shape for k, v in hopper.items()} == shapes
  for k, v in hopper.items():
    assert v.dtype == (bool if k in ("terminals", "timeouts") else np.float32), k
  assert np.all(np.abs(hopper["actions"]) <= 1)
  np.testing.assert_allclose(hopper["infos/action_log_probs"], np.log(1 / 8), rtol=1e-6)
  assert not np.any(hopper["terminals"] & hopper["timeouts"])
  data.validate(hopper, "generated", obs_dim=11, act_dim=3)


@pytest.mark.parametrize("which", ["hopper", "cheetah"])
def test_episode_structure_and_returns(request, which):
  arrays = request.getfixturevalue(which)
  episodes, tail = episode_slices(arrays)
  assert episodes
  for start, stop in episodes:
    length = stop - start
    assert arrays["timeouts"][stop - 1] == (length == 1000)
    assert arrays["terminals"][stop - 1] == (length < 1000)
    np.testing.assert_array_equal(arrays["next_observations"][start:stop - 1],
                                  arrays["observations"][start + 1:stop])
  assert len(arrays["rewards"]) - tail < 1000
  expected = [arrays["rewards"][a:b].astype(np.float64).sum() for a, b in episodes]
  np.testing.assert_allclose(data.episode_returns(arrays), expected, rtol=1e-12)


def test_halfcheetah_timeouts_every_1000_steps(cheetah):
  np.testing.assert_array_equal(np.flatnonzero(cheetah["timeouts"]), [999, 1999, 2999])
  assert not cheetah["terminals"].any()


@pytest.mark.parametrize("which, env_id", [("hopper", "Hopper-v5"), ("cheetah", "HalfCheetah-v5")])
def test_qpos_qvel_are_the_state_before_the_step(request, which, env_id):
  arrays = request.getfixturevalue(which)
  env = gym.make(env_id)
  env.reset(seed=0)
  rows = np.random.default_rng(0).choice(len(arrays["rewards"]), 150, replace=False)
  rows = np.union1d(rows, np.flatnonzero(arrays["terminals"])[:20])
  for i in rows:
    env.unwrapped.set_state(arrays["infos/qpos"][i].astype(np.float64),
                            arrays["infos/qvel"][i].astype(np.float64))
    np.testing.assert_allclose(env.unwrapped._get_obs(), arrays["observations"][i], atol=1e-5)
    obs, reward, terminated, _, _ = env.step(arrays["actions"][i])
    np.testing.assert_allclose(obs, arrays["next_observations"][i], atol=1e-5, err_msg=str(i))
    np.testing.assert_allclose(reward, arrays["rewards"][i], atol=1e-5, err_msg=str(i))
    if not arrays["timeouts"][i]:
      assert terminated == arrays["terminals"][i], i
  env.close()


def test_generation_is_seeded():
  a = data.generate_random("walker2d", 300, seed=5)
  b = data.generate_random("walker2d", 300, seed=5)
  c = data.generate_random("walker2d", 300, seed=6)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  assert not np.array_equal(a["actions"], c["actions"])


def test_policy_dataset_uses_act_fn_batches():
  seen = []

  def act_fn(obs, rng):
    seen.append(obs.shape)
    return np.zeros((len(obs), 3), np.float32), np.full(len(obs), -2.0, np.float32)

  out = data.generate_policy_dataset("hopper", act_fn, 500, seed=0, num_envs=4)
  assert set(seen) == {(4, 11)}
  assert len(out["rewards"]) == 500 and np.all(out["actions"] == 0)
  np.testing.assert_array_equal(out["infos/action_log_probs"], -2.0)


def test_stitch_medium_expert():
  def fake(n, ends, offset):
    a = {k: np.arange(n) + offset for k in ("observations", "actions", "rewards")}
    a["terminals"] = np.zeros(n, bool)
    a["timeouts"] = np.zeros(n, bool)
    for i, key in ends:
      a[key][i] = True
    return a

  medium = fake(10, [(2, "terminals"), (6, "timeouts")], 0)  # rows 7-9 are a partial episode
  expert = fake(5, [(4, "timeouts")], 100)
  out = data.stitch_medium_expert(medium, expert)
  np.testing.assert_array_equal(out["rewards"], [0, 1, 2, 3, 4, 5, 6, 100, 101, 102, 103, 104])
  np.testing.assert_array_equal(np.flatnonzero(out["timeouts"]), [6, 11])
  assert set(out) == {"observations", "actions", "rewards", "terminals", "timeouts"}
  assert len(data.stitch_medium_expert(medium, expert, maxlen=9)["rewards"]) == 9
  with pytest.raises(data.DatasetError, match="no terminal or timeout"):
    data.stitch_medium_expert(fake(5, [], 0), expert)


# ---------------------------------------------------------------- minari

def test_minari_round_trip(tmp_path, hopper):
  episodes = data.d4rl_to_minari(hopper)
  assert sum(len(e["actions"]) for e in episodes) == 3000
  assert episodes[-1]["truncations"][-1] and not episodes[-1]["terminations"][-1]
  out = data.write_minari(tmp_path, "adaptive_q/hopper/random-v0", episodes, "Hopper-v5",
                          ref_min_score=-20.272305, ref_max_score=3234.3)
  meta = json.loads((out / "metadata.json").read_text())
  assert meta["total_steps"] == 3000 and meta["total_episodes"] == len(episodes)
  loaded = data.load_minari("adaptive_q/hopper/random-v0", root=tmp_path, obs_dim=11, act_dim=3)
  expected = data.qlearning_transitions(hopper, mode="exact")
  for k in expected:
    np.testing.assert_array_equal(loaded[k], expected[k], err_msg=k)
  np.testing.assert_array_equal(data.load_minari(out.parent)["rewards"], expected["rewards"])
  with pytest.raises(data.DatasetError, match="already exists"):
    data.write_minari(tmp_path, "adaptive_q/hopper/random-v0", episodes, "Hopper-v5")
  with pytest.raises(data.DatasetError, match="No Minari dataset"):
    data.load_minari("adaptive_q/hopper/none-v0", root=tmp_path)


def test_real_minari_loads_our_export(tmp_path, monkeypatch, hopper):
  minari = pytest.importorskip("minari", reason="the minari package (test extra) is not installed")
  monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
  episodes = data.d4rl_to_minari(hopper)
  data.write_minari(tmp_path, "adaptive_q/hopper/random-v0", episodes, "Hopper-v5",
                    ref_min_score=-20.272305, ref_max_score=3234.3, author="tests")
  ds = minari.load_dataset("adaptive_q/hopper/random-v0")
  assert ds.total_episodes == len(episodes) and ds.total_steps == 3000
  assert ds.env_spec.id == "Hopper-v5"
  assert ds.observation_space == gym.make("Hopper-v5").observation_space
  for ours, theirs in zip(episodes, ds.iterate_episodes(), strict=True):
    for k in ("observations", "actions", "rewards", "terminations", "truncations"):
      np.testing.assert_array_equal(getattr(theirs, k), ours[k], err_msg=k)
  np.testing.assert_allclose(minari.get_normalized_score(ds, np.array([3234.3])), 1.0)


# ---------------------------------------------------------------- registry

def test_registry_names(monkeypatch, tmp_path):
  assert len(data.TASKS) == 15
  assert data.TASKS["walker2d_medium_replay"] == ("walker2d", "medium_replay")
  monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path))
  assert data.dataset_path("hopper_medium_expert") == tmp_path / "hopper_medium_expert-v0aq.hdf5"
  with pytest.raises(data.DatasetError, match="Unknown task 'hopper'.*hopper_random"):
    data.get_dataset("hopper")
  # a missing expert behaviour policy (an empty policy dir: all three envs' now ship) is
  # reported with the command that trains it
  monkeypatch.setenv("ADAPTIVE_Q_POLICY_DIR", str(tmp_path / "no_policies"))
  with pytest.raises(data.DatasetError,
                     match="halfcheetah expert behaviour policy is missing.*train_behavior --env=halfcheetah --expert"):
    data.get_dataset("halfcheetah_expert")


def test_get_dataset_generates_random_once(monkeypatch, tmp_path):
  monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path))
  path = data.get_dataset("hopper_random", num_transitions=1200, progress=False)
  assert path == tmp_path / "hopper_random-n1200-v0aq.hdf5" and data.num_rows(path) == 1200
  raw = data.read_d4rl(path)
  assert raw["metadata/env_id"] == b"Hopper-v5" and raw["metadata/seed"] == 0
  stamp = path.stat().st_mtime_ns
  assert data.get_dataset("hopper_random", 1200) == path and path.stat().st_mtime_ns == stamp
  small = data.get_dataset("hopper_random", 5, progress=False)
  assert small == tmp_path / "hopper_random-n5-v0aq.hdf5"
  # the default name (what experiments.run trains on) is never taken by another size ...
  assert registry.dataset_path("hopper_random") == tmp_path / "hopper_random-v0aq.hdf5"
  assert not registry.dataset_path("hopper_random").exists()
  # ... and a file of another size there (older adaptive_q wrote one) is refused, not used
  shutil.copy(path, registry.dataset_path("hopper_random"))
  with pytest.raises(data.DatasetError, match="hopper_random-v0aq.hdf5 has 1200 rows but 1000000 "
                                              "were expected .*--dataset_path="):
    data.load_task("hopper_random")


def test_quick_profile_reads_a_smaller_dataset_named_apart(monkeypatch, tmp_path):
  """The quick profile's first run builds 100K rows, not 1M (seconds, not minutes), under the
  -n name; the paper profile's file name and size are unchanged; medium_replay is the shipped
  buffer at both."""
  from adaptive_q import config as config_lib, runner
  monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path))
  sizes = {p: config_lib.dataset_transitions("hopper_random", p) for p in ("paper", "quick")}
  assert sizes == {"paper": None, "quick": 100_000}
  assert [registry.dataset_path("hopper_random", n).name for n in sizes.values()] == [
      "hopper_random-v0aq.hdf5", "hopper_random-n100000-v0aq.hdf5"]
  assert [config_lib.dataset_transitions("hopper_medium_replay", p) for p in sizes] == [None] * 2
  # what a quick run loads: its size's file, built on first use (300 rows here, to stay quick)
  monkeypatch.setitem(config_lib.PROFILE_TRANSITIONS, "quick", 300)
  quick = config_lib.make_config("hopper_random", profile="quick")
  dataset, path = runner.load_dataset(quick, None, "d4rl", progress=False, profile="quick")
  assert path == str(tmp_path / "hopper_random-n300-v0aq.hdf5") and data.num_rows(path) == 300
  assert len(dataset["rewards"]) == len(data.load_d4rl(path)["rewards"])
  assert sorted(p.name for p in tmp_path.iterdir()) == ["hopper_random-n300-v0aq.hdf5"]


def test_make_datasets_builds_the_size_a_profile_reads(monkeypatch, tmp_path, capsys):
  """--profile=quick builds the quick profile's file, which experiments.run then reads (no
  --dataset_path hint); another --num_transitions gets the hint."""
  from absl import flags
  from absl.testing import flagsaver
  from adaptive_q import config as config_lib
  from experiments import make_datasets
  monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path))
  monkeypatch.setitem(config_lib.PROFILE_TRANSITIONS, "quick", 300)
  parsed = flags.FLAGS.is_parsed()
  flags.FLAGS.mark_as_parsed()
  try:
    with flagsaver.flagsaver(profile="quick"):
      make_datasets.build("hopper_random")
      assert "does not pick it up" not in capsys.readouterr().out
      assert [p.name for p in tmp_path.iterdir()] == ["hopper_random-n300-v0aq.hdf5"]
    with flagsaver.flagsaver(profile="quick", num_transitions=200):
      make_datasets.build("hopper_random")
      assert (f"no profile's size, so experiments.run does not pick it up: train on it with "
              f"`python -m experiments.run --config=hopper_random --dataset_path="
              f"{tmp_path}/hopper_random-n200-v0aq.hdf5`") in capsys.readouterr().out
  finally:
    if not parsed:
      flags.FLAGS.unparse_flags()


def test_make_datasets_summary(tmp_path, hopper):
  from experiments import make_datasets
  path = data.write_d4rl(tmp_path / "h.hdf5", hopper)
  line = make_datasets.summary("hopper_random", path, hopper)
  n_eps = len(data.episode_returns(hopper))
  assert line.startswith(f"hopper_random: 3000 rows, {n_eps} episodes, return mean")
  assert "normalized" in line and data.dataset_checksum(path)[:16] in line


def test_dataset_table_names_the_expert_gap():
  """datasets.md's paragraph on the expert rows: each snapshot's return against D4RL's
  reference, and the envs whose expert is well below it named as weaker than D4RL's."""
  from experiments import dataset_table
  row = lambda task, ret: {"task": task, "rows": 10, "episodes": 1, "terminals": 0, "mean": 1.0,
                           "min": 1.0, "max": 1.0, "normalized": 1.0, "behaviour": "",
                           "behaviour_return": ret}
  text = dataset_table.render([row("walker2d_expert", 4539.06), row("halfcheetah_expert", 8311.1),
                               row("halfcheetah_medium", 4254.4)], [])
  assert "walker2d 4,539 of 4,592 (99 %), halfcheetah 8,311 of 12,135 (68 %)." in text
  assert ("halfcheetah's expert stopped below the reference at the 1M-step budget (D4RL's expert "
          "was trained further), so its expert and medium_expert rows are weaker than D4RL's."
          in text)
  assert "walker2d's expert" not in text
  assert "Expert rows" not in dataset_table.render([row("halfcheetah_medium", 4254.4)], [])
