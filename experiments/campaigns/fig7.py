"""Figure 7 (Appendix C, extra ablation study on halfcheetah): GCQL, GCQL_WG (without the greedy
update scheme, with the two-level buffer: W = 1), GCQL_WGO (without the greedy scheme and without
the online-offline buffer: every batch from the offline buffer with W = 1) and CQL, section 5.1's
protocol.

Where the paper is silent, the reading its text supports:
- Datasets: all five halfcheetah datasets. The text names panels (c), (d) and (e) as the
  datasets that are "not optimal or near-optimal", so the figure has at least five panels with
  two (near-)optimal ones first: expert and medium-expert, then medium, medium-replay, random
  (the order of those three is not recoverable from the text; (d) is where GCQL_WGO and CQL are
  unstable).
- Seeds: 3, as the ablation of section 5.3 that this one extends ("averaged over three different
  random seeds").

GCQL's and CQL's cells are Table 1's halfcheetah runs (seeds 0-2), read from table1 (`reuse`).
Note: with every batch offline, gcql_wgo draws exactly what gcql_wo draws (W = 1 on all).
"""


def get_config():
  return dict(
      tasks=[f"halfcheetah_{kind}" for kind in
             ("expert", "medium_expert", "medium", "medium_replay", "random")],
      algos=["gcql", "gcql_wg", "gcql_wgo", "cql"],
      seeds=3,
      profile="paper",
      overrides={},
      reuse=["table1"],
  )
