"""OORB: FIFO semantics, Algorithm 1's sampling rule, and the device mirror row by row."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_q.config import ReplayConfig
from adaptive_q.replay import (FIELDS, DeviceReplay, OnlineOfflineReplay, RingBuffer, rows_at,
                               offline_positions, online_positions, sample_device)


def rows(start, n, obs=3, act=2):
  """Rows whose every field encodes its global index, so order is checkable."""
  i = np.arange(start, start + n, dtype=np.float32)
  return {"observations": np.repeat(i[:, None], obs, 1), "actions": np.repeat(i[:, None], act, 1),
          "rewards": i, "next_observations": np.repeat(i[:, None] + 0.5, obs, 1), "dones": i % 2}


def test_ring_buffer_fifo_and_eviction():
  buf = RingBuffer(5, rows(0, 1))
  buf.add(rows(0, 3))
  np.testing.assert_array_equal(buf.get(np.arange(3))["rewards"], [0, 1, 2])
  buf.add(rows(3, 4))  # 7 rows into capacity 5: the two oldest are gone
  assert len(buf) == 5 and buf.total_added == 7
  np.testing.assert_array_equal(buf.get(np.arange(5))["rewards"], [2, 3, 4, 5, 6])
  buf.add(rows(7, 12))  # more than capacity in one call
  np.testing.assert_array_equal(buf.get(np.arange(5))["rewards"], [14, 15, 16, 17, 18])
  assert buf.total_added == 19
  with pytest.raises(IndexError):
    buf.get([5])
  with pytest.raises(ValueError, match="fields"):
    buf.add({"rewards": np.zeros(1)})


def test_ring_buffer_state_round_trip():
  buf = RingBuffer(4, rows(0, 1))
  buf.add(rows(0, 6))
  again = RingBuffer.from_state_dict(4, buf.state_dict(), rows(0, 1))
  np.testing.assert_array_equal(again.get(np.arange(4))["rewards"], buf.get(np.arange(4))["rewards"])
  assert again.total_added == 6


def test_sampling_respects_t_start_and_p():
  cfg = ReplayConfig(online_capacity=50, offline_capacity=1000, online_prob=0.3, t_start=40)
  oorb = OnlineOfflineReplay(rows(1000, 100), cfg)
  rng = np.random.default_rng(0)
  oorb.add(rows(0, 40))  # S_on = 40, not > T_s: offline only
  _, w, src = oorb.stage(rng, 200, 4)
  assert not src.any() and np.all(w == 1.0)
  oorb.add(rows(40, 30))  # S_on = 70 > 40
  batches, w, src = oorb.stage(rng, 4000, 8)
  frac = src.mean()
  assert abs(frac - 0.3) < 4 * np.sqrt(0.3 * 0.7 / 4000), frac
  np.testing.assert_array_equal(w, np.where(src, 0.0, 1.0))
  # online batches only hold the newest 50 online rows (FIFO), offline ones anything held
  on = batches["rewards"][src]
  assert on.min() >= 20 and on.max() < 70
  off = batches["rewards"][~src]
  assert set(np.unique(off)) <= set(range(0, 70)) | set(range(1000, 1100))
  assert (off >= 1000).any() and (off < 70).any()


def test_one_buffer_methods_never_sample_online():
  oorb = OnlineOfflineReplay(rows(0, 10), ReplayConfig(online_prob=0.0, t_start=0))
  oorb.add(rows(10, 100))
  assert not oorb.stage(np.random.default_rng(0), 100, 2)[2].any()


@pytest.mark.parametrize("online_capacity,offline_capacity", [(5, 100), (4, 12)])
def test_device_mirror_equals_host_buffers(online_capacity, offline_capacity):
  """Every logical row of both device buffers equals the host ring buffers' row, including
  when the offline buffer starts evicting dataset rows."""
  cfg = ReplayConfig(online_capacity=online_capacity, offline_capacity=offline_capacity)
  dataset = rows(100, 7)
  hosts = [OnlineOfflineReplay(dataset, cfg) for _ in range(2)]
  dev = DeviceReplay.create(dataset, num_seeds=2, max_online=9)
  for chunk in range(3):
    new = [rows(10 * s + 3 * chunk, 3) for s in range(2)]  # seeds get different rows
    for h, r in zip(hosts, new):
      h.add(r)
    dev = dev.add({k: np.stack([r[k] for r in new]) for k in FIELDS})
  d = 7
  for s, h in enumerate(hosts):
    n = int(dev.num_online[s])
    online_s = {k: v[s] for k, v in dev.online.items()}
    for buf, positions in [
        (h.offline, lambda u: offline_positions(n, d, offline_capacity, u)),
        (h.online, lambda u: d + online_positions(n, online_capacity, u))]:
      held = len(buf)
      u = (np.arange(held) + 0.5) / held  # one draw in each row's bucket
      got = rows_at(dev.dataset, online_s, positions(jnp.asarray(u, jnp.float32)), d)
      want = buf.get(np.arange(held))
      for k in FIELDS:
        np.testing.assert_array_equal(np.asarray(got[k]), want[k])


def test_device_sampling_rule():
  cfg = ReplayConfig(batch_size=4, online_capacity=20, offline_capacity=1000, online_prob=0.5,
                     t_start=5, weight_online=0.0, weight_offline=1.0)
  dev = DeviceReplay.create(rows(1000, 50), num_seeds=3, max_online=30)
  dev = dev.add({k: np.stack([v] * 3) for k, v in rows(0, 5).items()})  # 5 rows: not > T_s
  sample = jax.jit(lambda key: sample_device(dev, jax.random.split(key, 3), cfg))
  _, w, src = jax.vmap(sample)(jax.random.split(jax.random.PRNGKey(0), 200))
  assert not np.asarray(src).any() and np.all(np.asarray(w) == 1.0)
  dev = dev.add({k: np.stack([v] * 3) for k, v in rows(5, 25).items()})  # 30 > T_s
  sample = jax.jit(lambda key: sample_device(dev, jax.random.split(key, 3), cfg))
  batch, w, src = jax.vmap(sample)(jax.random.split(jax.random.PRNGKey(1), 2000))
  src = np.asarray(src)
  assert abs(src.mean() - 0.5) < 4 * np.sqrt(0.25 / src.size), src.mean()
  np.testing.assert_array_equal(np.asarray(w), np.where(src, 0.0, 1.0))
  r = np.asarray(batch["rewards"])  # [draws, seeds, B]
  assert r[src].min() >= 10 and r[src].max() < 30  # the 20 newest online rows


def test_gcql_wgo_draws_every_batch_offline_with_w_1():
  """GCQL_WGO (Appendix C: no greedy scheme, no two-level buffer): once the online buffer is past
  T_s, gcql_wg draws about half its batches online (W = 1 there too), gcql_wgo none, batch for
  batch the draws of gcql_wo, all with W = 1."""
  from adaptive_q.config import make_config
  small = dict(batch_size=4, online_capacity=20, offline_capacity=1000, t_start=5)
  dev = DeviceReplay.create(rows(1000, 50), num_seeds=3, max_online=30)
  dev = dev.add({k: np.stack([v] * 3) for k, v in rows(0, 30).items()})  # 30 > T_s
  draws = {}
  for algo in ("gcql_wg", "gcql_wo", "gcql_wgo"):
    cfg = dataclasses.replace(make_config("hopper_random", algo).replay, **small)
    sample = jax.jit(lambda key: sample_device(dev, jax.random.split(key, 3), cfg))
    draws[algo] = jax.vmap(sample)(jax.random.split(jax.random.PRNGKey(2), 500))
  batch, w, src = draws["gcql_wgo"]
  assert not np.asarray(src).any() and np.all(np.asarray(w) == 1.0)
  assert 0.4 < np.asarray(draws["gcql_wg"][2]).mean() < 0.6
  assert np.all(np.asarray(draws["gcql_wg"][1]) == 1.0)
  for k in FIELDS:
    np.testing.assert_array_equal(np.asarray(batch[k]), np.asarray(draws["gcql_wo"][0][k]))


def test_packed_datasets_each_learner_samples_its_own():
  """Three learners on two datasets stored once, end to end: each learner's logical rows (its
  dataset ++ its online rows) equal its own host buffers', eviction included; OORB's draws read
  only its own dataset."""
  cfg = ReplayConfig(batch_size=64, online_capacity=5, offline_capacity=9, online_prob=0.5,
                     t_start=2)
  datasets, dataset_of = [rows(100, 7), rows(200, 4)], [1, 0, 1]
  dev = DeviceReplay.pack(datasets, dataset_of, max_online=9)
  assert dev.dataset["rewards"].shape == (11,) and dev.max_dataset_size == 7
  np.testing.assert_array_equal(dev.dataset_start, [7, 0, 7])
  np.testing.assert_array_equal(dev.dataset_size, [4, 7, 4])
  hosts = [OnlineOfflineReplay(datasets[d], cfg) for d in dataset_of]
  for chunk in range(3):
    new = [rows(10 * s + 3 * chunk, 3) for s in range(3)]
    for h, r in zip(hosts, new):
      h.add(r)
    dev = dev.add({k: np.stack([r[k] for r in new]) for k in FIELDS})
  for s, h in enumerate(hosts):
    n, d, start = int(dev.num_online[s]), int(dev.dataset_size[s]), int(dev.dataset_start[s])
    online_s = {k: v[s] for k, v in dev.online.items()}
    for buf, positions in [(h.offline, lambda u: offline_positions(n, d, cfg.offline_capacity, u)),
                           (h.online, lambda u: d + online_positions(n, cfg.online_capacity, u))]:
      u = (np.arange(len(buf)) + 0.5) / len(buf)
      got = rows_at(dev.dataset, online_s, positions(jnp.asarray(u, jnp.float32)), d, start)
      for k in FIELDS:
        np.testing.assert_array_equal(np.asarray(got[k]), buf.get(np.arange(len(buf)))[k])
  batch, _, _ = jax.jit(lambda key: sample_device(dev, jax.random.split(key, 3), cfg))(
      jax.random.PRNGKey(0))
  r = np.asarray(batch["rewards"])
  assert set(np.unique(r[1])) <= set(range(100, 107)) | set(range(10, 19))
  for s in (0, 2):
    assert set(np.unique(r[s])) <= set(range(200, 204)) | set(range(10 * s, 10 * s + 9))
