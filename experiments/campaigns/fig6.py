"""Figure 6 (section 5.4 and Appendix B, "different possibility setting on walker2d task across
three random seeds"): GCQL with the probability p of sampling a batch from the online buffer at
0.3, 0.4, 0.5 (the default), 0.6 and 0.7 ("p is tested with 0.3, 0.4, 0.5, 0.6 and 0.7";
GCQL-X in the legend), 3 seeds, section 5.1's protocol otherwise.

Datasets (the caption says only "walker2d task"): all five walker2d datasets. Section 5.4 reads
the figure per dataset: "methods with higher p performs better on the medium and medium-replay
tasks, while the ones with lower p perform better on the other tasks", and p = 0.5 is the only
one with "a clear performance improvement in both the medium and random datasets".

p = 0.5 is Table 1's walker2d gcql runs (seeds 0-2), read from table1 (`reuse`).
"""


def get_config():
  return dict(
      tasks=[f"walker2d_{kind}" for kind in
             ("random", "medium", "expert", "medium_expert", "medium_replay")],
      algos=["gcql"],
      variants={f"gcql_p{p}": dict(algo="gcql", overrides={"online_prob": p})
                for p in (0.3, 0.4, 0.6, 0.7)},
      seeds=3,
      profile="paper",
      overrides={},
      reuse=["table1"],
  )
