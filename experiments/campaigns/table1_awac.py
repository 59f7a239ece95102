"""Table 1's AWAC column under the paper's protocol: AWAC (the awac preset: CORL's fine-tuning
AWAC, one buffer) on the 15 tasks, 5 seeds, section 5.1's schedule (100K offline updates, then
90 x {1K env steps, 10K updates}).

The paper does not run AWAC: its numbers are copied from AWAC's own paper (Nair et al., 2020) at
500K online steps, so this column answers another question (AWAC with GCQL's 90K steps) and is
the queue's last slice: table1.py reads these cells from here (`reuse`).
"""

ENVS = ("walker2d", "hopper", "halfcheetah")
DATASETS = ("random", "medium", "expert", "medium_expert", "medium_replay")


def get_config():
  return dict(
      tasks=[f"{env}_{kind}" for kind in DATASETS for env in ENVS],
      algos=["awac"],
      seeds=5,
      profile="paper",
      overrides={},
  )
