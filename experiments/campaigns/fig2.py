"""Figure 2 (section 4.1, the illustrative example): CQL and REDQ learning curves on
hopper-medium-replay, "averaged performance across five random seeds" with a one-std band.

Protocol (4.1): pre-train on the dataset for 100K updates, then alternate 1K env steps and 10K
updates until 90K online steps: section 5.1's protocol, with the same methods as Table 1. So its
cells are Table 1's hopper_medium_replay x {cql, redq} x 5 seeds, read from the table1 campaign
(`reuse`); this file plans nothing of its own.
"""


def get_config():
  return dict(
      tasks=["hopper_medium_replay"],
      algos=["cql", "redq"],
      seeds=5,
      profile="paper",
      overrides={},
      reuse=["table1"],
  )
