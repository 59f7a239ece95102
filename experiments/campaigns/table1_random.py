"""Table 1, random datasets: GCQL, CQL and REDQ on the three random tasks, 5 seeds each, paper
protocol (100K offline updates, then 90 x {1K env steps, 10K updates}). The first slice of
table1.py (the same cells, which table1 reads from here): the rows where the paper's method
differs most from the baselines, so the most telling per GPU-minute."""


def get_config():
  return dict(
      tasks=["hopper_random", "walker2d_random", "halfcheetah_random"],
      algos=["gcql", "cql", "redq"],
      seeds=5,          # seeds 0..4; a list such as [5, 6] adds seeds to a finished campaign
      profile="paper",
      overrides={},     # experiments.run flags for every job, e.g. {"compute_dtype": "bfloat16"}
  )
