"""Table 1 (section 5.2) and its curves (Appendix A, Figure 4): GCQL, CQL and REDQ on the 15 D4RL
MuJoCo tasks (walker2d, hopper, halfcheetah x random, medium, expert, medium-expert,
medium-replay; v0 in the paper), 5 seeds each ("the average test performance across five random
seeds"), the protocol of section 5.1 for every task with no per-task tuning: 100K offline updates
(T_initial), then 90 x {1K env steps (T_on), 10K updates (T_off)}, p = 0.5, online buffer 20K,
offline buffer 3M, N = 5 critics. The table reports the max over training of the normalized test
score, mean +- std over seeds.

AWAC is an extra column. The paper does not run it: its AWAC numbers are copied from AWAC's own
paper (Nair et al., 2020) at 500K online steps. Here it runs under this protocol (90K online
steps, the same schedule), so our AWAC cell and the paper's are different experiments; the page
says so beside them.

The random rows are table1_random's cells (the same tasks, methods, seeds, profile and no
overrides) and the AWAC column is table1_awac's: `reuse` reads them from those campaigns, which
plan them (table1_random first in the queue, table1_awac last); this one plans GCQL, CQL and
REDQ on the other 12 tasks.
"""

ENVS = ("walker2d", "hopper", "halfcheetah")
DATASETS = ("random", "medium", "expert", "medium_expert", "medium_replay")


def get_config():
  return dict(
      tasks=[f"{env}_{kind}" for kind in DATASETS for env in ENVS],  # the table's row order
      algos=["gcql", "cql", "redq", "awac"],
      seeds=5,
      profile="paper",
      overrides={},
      reuse=["table1_random", "table1_awac"],
  )
