"""Figure 10 (Appendix F, the official online REDQ): REDQ-ONLINE (the redq_online preset: official
REDQ's defaults, N = 10 critics, UTD 20, learning from scratch without the dataset) against GCQL
and CQL, which learn from the dataset and the same 90K online steps.

Where the paper is silent, the reading its text supports:
- Tasks: all 15. Appendix F compares on the random dataset of each env ("hopper-random and
  halfcheetah-random", "except for the walker2d-random dataset") and on good datasets ("including
  the expert dataset"), so the panels span every dataset quality: those of Figure 4, whose GCQL
  and CQL curves this figure shows.
- Seeds: 5, as those GCQL and CQL curves (Table 1's runs).

GCQL's and CQL's cells are Table 1's, read from table1 (`reuse`). REDQ-ONLINE reads no dataset,
so its run on one task of an env is its run on every task of that env: the campaign tool runs it
once per env (on the env's first task here) and the page draws it in all five panels.
"""

ENVS = ("walker2d", "hopper", "halfcheetah")
DATASETS = ("random", "medium", "expert", "medium_expert", "medium_replay")


def get_config():
  return dict(
      tasks=[f"{env}_{kind}" for kind in DATASETS for env in ENVS],
      algos=["gcql", "cql", "redq_online"],
      seeds=5,
      profile="paper",
      overrides={},
      reuse=["table1"],
  )
