"""The campaign `bash experiments/lease.sh rehearse` runs in place of the queue's next one: two
jobs on hopper_random's quick-size dataset (which the chain's datasets stage builds), the first
a quick-profile run that finishes, the second one too long for the rehearsal's minutes, so that
`--max_minutes` stops it with a checkpoint (exit 75) and the poll packs an unfinished run. The
second is long by its iterations (1,000 of T_on = 10 env steps and T_off = 1,000 updates: 1M
updates in all), not by its online rows, so that its checkpoint stays small to the end (about
2 MiB: 10K online rows) and travels: the planner splits it across leases (plan.py)."""


def get_config():
  return dict(
      tasks=["hopper_random"],
      algos=["gcql"],
      variants={"gcql_long": dict(algo="gcql", overrides=dict(
          online_steps=10_000, t_online=10, t_offline=1_000))},
      seeds=1,
      profile="quick",
      overrides={},
      pack_variants=False,
  )
