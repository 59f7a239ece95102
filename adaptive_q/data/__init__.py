"""Offline datasets: D4RL and Minari files, generation in Gymnasium v5 envs, reference scores."""
from adaptive_q.data.d4rl import (DatasetError, dataset_checksum, episode_ends, episode_returns,
                                  load_d4rl, num_rows, qlearning_transitions, read_d4rl, validate,
                                  write_d4rl)
from adaptive_q.data.generate import (generate_policy_dataset, generate_random,
                                      stitch_medium_expert, uniform_policy)
from adaptive_q.data.minari import d4rl_to_minari, load_minari, write_minari
from adaptive_q.data.registry import (TASKS, data_dir, dataset_path, get_dataset,
                                      load_task)
from adaptive_q.data.scores import normalized_score, reference_scores

__all__ = [
  "DatasetError", "dataset_checksum", "episode_ends", "episode_returns", "load_d4rl", "num_rows",
  "qlearning_transitions", "read_d4rl", "validate", "write_d4rl",
  "generate_policy_dataset", "generate_random", "stitch_medium_expert", "uniform_policy",
  "d4rl_to_minari", "load_minari", "write_minari", "TASKS", "data_dir",
  "dataset_path", "get_dataset", "load_task", "normalized_score", "reference_scores",
]
