"""Figure 5 (section 5.4 and Appendix B, "different offline update steps on walker2d task across
three random seeds"): GCQL with T_initial = 2e5 or 5e4 (GCQL-i2e5, GCQL-i5e4) and with T_off =
2e4 or 5e3 (GCQL-o2e4, GCQL-o5e3) beside the default (T_initial 1e5, T_off 1e4), 3 seeds.

Where the paper is silent, the reading its text supports:
- Datasets: all five walker2d datasets. Section 5.4 concludes the method is insensitive to
  T_initial and T_off "especially for datasets with not poor quality, e.g., datasets except for
  the random one", a comparison across walker2d's datasets, as in Figure 3.
- Schedule: only the named value changes; T_on stays 1K and the run still ends at 90K online
  steps, so the total updates become T_initial + 90 T_off (1.1M, 0.95M, 1.9M, 0.55M). Section
  5.4 fixes "the online exploration step as 1K for each iteration" because limited interaction is
  the method's point, and 5.1's 1M updates is what the defaults add up to (100K + 90 x 10K);
  keeping 1M with T_off = 2e4 would stop at 45K online steps, another interaction budget.
- GCQL-o5e3 fuses 5K updates per compiled call (updates_per_call must divide T_off): speed only.

The default column is Table 1's walker2d gcql runs (seeds 0-2), read from table1 (`reuse`).
"""


def get_config():
  return dict(
      tasks=[f"walker2d_{kind}" for kind in
             ("random", "medium", "expert", "medium_expert", "medium_replay")],
      algos=["gcql"],
      variants={
          "gcql_i2e5": dict(algo="gcql", overrides={"t_initial": 200_000}),
          "gcql_i5e4": dict(algo="gcql", overrides={"t_initial": 50_000}),
          "gcql_o2e4": dict(algo="gcql", overrides={"t_offline": 20_000}),
          "gcql_o5e3": dict(algo="gcql", overrides={"t_offline": 5_000,
                                                    "updates_per_call": 5_000}),
      },
      seeds=3,
      profile="paper",
      overrides={},
      reuse=["table1"],
  )
