"""adaptive_q: Adaptive Q-learning / GCQL (greedy-conservative Q-ensemble learning) in JAX.

  from adaptive_q import make_update_fn
  init_fn, update_fn = make_update_fn(make_config("hopper_random"))

Submodules: config, networks, losses, agents (the update rules), replay, loop, envs (the task
table, Gymnasium and MJX backends), data (D4RL / Minari readers and writers, our generated
datasets), runner.
"""
from adaptive_q.config import AgentConfig, Config, ReplayConfig, ScheduleConfig, make_config
from adaptive_q.agents import TrainState, make_update_fn, make_update_many_fn
from adaptive_q.agents.gcql import GCQLLearner as Learner  # its name before adaptive_q.agents
from adaptive_q.replay import DeviceReplay, OnlineOfflineReplay, RingBuffer

__all__ = ["AgentConfig", "Config", "ReplayConfig", "ScheduleConfig", "make_config", "Learner",
           "TrainState", "make_update_fn", "make_update_many_fn", "DeviceReplay",
           "OnlineOfflineReplay", "RingBuffer"]
