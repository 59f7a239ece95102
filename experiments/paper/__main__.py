r"""The paper's tables and figures from the committed runs, and the queue of what is left:

  python -m experiments.paper --out=experiments/results/paper   # README.md, PNGs, paper.json
  python -m experiments.paper next                              # the campaign a lease runs next

`next` prints the name of the first campaign in queue order (experiments/paper/layout.py QUEUE)
with a job pending, or nothing (exit status 1) once every cell is done; a lease runs
`python -m experiments.campaign run --campaign=$(python -m experiments.paper next)`.
"""
from __future__ import annotations

import os
import sys

from absl import app, flags

from experiments.campaign import grid
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from experiments.paper import layout, page, queue

FLAGS = flags.FLAGS
flags.DEFINE_string("out", "experiments/results/paper", "Folder of the page (README.md, PNGs, "
                    "paper.json).")
flags.DEFINE_string("results_root", "experiments/results", "Where the campaign folders are.")
flags.DEFINE_float("budget_min", 20.0, "GPU-minutes one job may take, as the campaign tool's.")
flags.DEFINE_string("bench", timing.DEFAULT_BENCH, "Throughput table for the time model.")


def main(argv):
  if len(argv) > 2 or (len(argv) == 2 and argv[1] != "next"):
    raise app.UsageError("give no command (render the page) or `next`")
  try:
    timing.check_minutes("budget_min", FLAGS.budget_min)
    grid.check_results_root(FLAGS.results_root)
    model = timing.TimeModel.from_flags(FLAGS.bench, [], 0.75, 90.0, 150.0)  # CampaignError
    if len(argv) == 2:
      first = queue.next_job(queue.lazy(layout.QUEUE, FLAGS.results_root, FLAGS.budget_min * 60,
                                        model))
      if first is None:
        print("every cell of the queue is done", file=sys.stderr)
        sys.exit(1)
      print(first[0].campaign.name)
      return
    if not os.path.isdir(FLAGS.results_root):  # `next` takes a fresh lease's empty root
      raise campaign_spec.CampaignError(
          f"--results_root={FLAGS.results_root} does not exist: the page would show no runs; "
          "pass the folder the campaign folders are in")
    page.check_out(FLAGS.out)
    entries = queue.build(layout.QUEUE, FLAGS.results_root, FLAGS.budget_min * 60, model)
    page.render(list(layout.PAPER), entries, FLAGS.results_root, FLAGS.out, FLAGS.budget_min,
                model, FLAGS.bench)
    print(f"wrote {FLAGS.out}/README.md")
  except campaign_spec.CampaignError as e:
    print(f"CampaignError: {e}", file=sys.stderr)
    sys.exit(1)


if __name__ == "__main__":
  app.run(main)
