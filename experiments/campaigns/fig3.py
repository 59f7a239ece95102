"""Figure 3 (section 5.3, ablation study): GCQL and its four variants on walker2d, all five
datasets ("We test all 5 kinds of offline dataset for the task Walker2d"), "results averaged over
three different random seeds", section 5.1's protocol for every cell.

  gcql_we  GCQL without the ensemble: two Q functions, as CQL
  gcql_wo  without the online replay buffer: every batch from the offline buffer (p = 0)
  gcql_wg  without the greedy strategy: W fixed to 1
  gcql_wc  without the conservative term: W fixed to 0

GCQL's cells are Table 1's walker2d gcql runs (seeds 0-2 of its 5), read from the table1
campaign (`reuse`); the four variants are planned here.
"""


def get_config():
  return dict(
      tasks=[f"walker2d_{kind}" for kind in
             ("random", "medium", "expert", "medium_expert", "medium_replay")],
      algos=["gcql", "gcql_we", "gcql_wo", "gcql_wg", "gcql_wc"],
      seeds=3,
      profile="paper",
      overrides={},
      reuse=["table1"],
  )
