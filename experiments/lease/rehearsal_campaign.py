"""The campaign `bash experiments/lease.sh rehearse` runs in place of the queue's next one: two
jobs on hopper_random's quick-size dataset (which the chain's datasets stage builds), the first
a quick-profile run that finishes, the second one too long for the rehearsal's minutes, so that
`--max_minutes` stops it with a checkpoint (exit 75) and the poll packs an unfinished run."""


def get_config():
  return dict(
      tasks=["hopper_random"],
      algos=["gcql"],
      variants={"gcql_long": dict(algo="gcql", overrides=dict(online_steps=1_000_000))},
      seeds=1,
      profile="quick",
      overrides={},
      pack_variants=False,
  )
