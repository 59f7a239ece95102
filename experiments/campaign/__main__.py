r"""Lease-sized campaigns (experiments/campaign/cli.py; --help lists the flags):

  python -m experiments.campaign plan    --campaign=table1_random --budget_min=20
  python -m experiments.campaign run     --campaign=table1_random --budget_min=20 [--minutes=20]
  python -m experiments.campaign status  --campaign=table1_random
  python -m experiments.campaign submit  --campaign=table1_random --executor=slurm
  python -m experiments.campaign pack    --campaign=table1_random --out=$OUT/table1_random.tgz
  python -m experiments.campaign collect --archive=DIR/table1_random.tgz
"""
from absl import app, flags

from experiments.campaign import cli

if __name__ == "__main__":
  cli.define_flags()
  flags.adopt_module_key_flags(cli)  # --help shows the main module's key flags: these
  app.run(cli.main)
