"""Replay: OORB's two buffers on the device (what training samples) and on the host.

  device.py  ReplayConfig (the buffers, W, the batch size), DeviceReplay (the dataset once,
             each seed's online rows; sharded placement), the `Sampler` interface and OORB's
             rule `sample_oorb`
  host.py    NumPy RingBuffer / OnlineOfflineReplay, for staging batches on the host
"""
from adaptive_q.replay.device import (FIELDS, PER_LEARNER, DeviceReplay, ReplayConfig, Sampler,
                                      dataset_to_rows, offline_positions, online_positions,
                                      per_learner, rows_at, sample_device, sample_oorb,
                                      transitions_to_rows)
from adaptive_q.replay.host import OnlineOfflineReplay, RingBuffer

__all__ = ["FIELDS", "PER_LEARNER", "DeviceReplay", "ReplayConfig", "Sampler", "dataset_to_rows",
           "offline_positions", "online_positions", "per_learner", "rows_at", "sample_device",
           "sample_oorb", "transitions_to_rows", "OnlineOfflineReplay", "RingBuffer"]
