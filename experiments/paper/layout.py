"""The paper's tables and figures as the page draws them: which campaign holds each one's cells,
its panels, its methods' legend names, and the order the queue runs the campaigns in.

A panel is a task (a figure has one per task of its campaign, in the campaign's order); a line
or a table column is a column of the campaign (an --algo preset or a named variant).
"""
from __future__ import annotations

import dataclasses
from typing import Optional


@dataclasses.dataclass(frozen=True)
class Experiment:
  """One table or figure of the paper."""
  key: str                     # file stem of its PNG (and its campaign's name in the paper)
  title: str                   # "Table 1", "Figure 3"
  campaign: str                # a name in experiments/campaigns/ or a path to a campaign file
  caption: str                 # what the paper shows, in its words
  labels: dict = dataclasses.field(default_factory=dict)  # column -> legend name
  panels: Optional[tuple] = None   # (rows, columns) of the panel grid; default one row
  by_column: bool = False      # fill the grid column by column (Table 1's order: a row per env)
  table1: bool = False         # Table 1's layout: the paper's numbers beside ours

  def label(self, column: str) -> str:
    return self.labels.get(column, column)


LABELS = {"gcql": "GCQL", "cql": "CQL", "redq": "REDQ", "awac": "AWAC", "gcql_we": "GCQL_WE",
          "gcql_wo": "GCQL_WO", "gcql_wg": "GCQL_WG", "gcql_wc": "GCQL_WC",
          "gcql_wgo": "GCQL_WGO", "td3bc": "TD3BC", "td3bc_gc": "TD3BCGC", "off2on": "OFF2ON",
          "redq_online": "REDQ-ONLINE"}

PAPER = (
    Experiment("table1", "Table 1 and Figure 4", "table1",
               "Performance of policies trained using 90K online interaction steps for GCQL, CQL "
               "and REDQ, and 500K online interaction for AWAC whose results are taken from "
               "Nair et al. (2020); the average over five seeds of the max test score; Figure 4: "
               "their training curves, a one-std band over seeds.", LABELS, (3, 5), True,
               table1=True),
    Experiment("fig2", "Figure 2", "fig2",
               "Learning curves on Hopper-medium-replay-v0, five seeds, one-std band: CQL and "
               "REDQ under the offline-online setting (section 4.1).", LABELS),
    Experiment("fig3", "Figure 3", "fig3", "Ablation study on the Walker2d task, three seeds "
               "(section 5.3).", LABELS),
    Experiment("fig5", "Figure 5", "fig5",
               "Different offline update steps on walker2d across three seeds: GCQL-i2e5 / -i5e4 "
               "(T_initial 2e5 / 5e4), GCQL-o2e4 / -o5e3 (T_off 2e4 / 5e3).",
               dict(LABELS, gcql="GCQL", gcql_i2e5="GCQL-i2e5", gcql_i5e4="GCQL-i5e4",
                    gcql_o2e4="GCQL-o2e4", gcql_o5e3="GCQL-o5e3")),
    Experiment("fig6", "Figure 6", "fig6",
               "Different possibility settings on walker2d across three seeds: GCQL-X samples a "
               "batch from the online buffer with probability X.",
               dict(LABELS, gcql="GCQL-0.5", **{f"gcql_p{p}": f"GCQL-{p}"
                                                 for p in (0.3, 0.4, 0.6, 0.7)})),
    Experiment("fig7", "Figure 7", "fig7", "Extra ablation study on Halfcheetah (Appendix C).",
               LABELS),
    Experiment("fig8", "Figure 8", "fig8",
               "TD3+BC (without state normalization) and TD3BCGC, its greedy-conservative "
               "variant with the online-offline buffer, three seeds, random / medium / "
               "medium-replay (Appendix D).", LABELS, (3, 3)),
    Experiment("fig9", "Figure 9", "fig9",
               "OFF2ON (Lee et al., 2021) against GCQL, four seeds, random / medium / "
               "medium-expert / medium-replay (Appendix E).", LABELS, (3, 4)),
    Experiment("fig10", "Figure 10", "fig10",
               "REDQ-ONLINE learns from scratch without the offline pre-training, while GCQL and "
               "CQL learn from both the offline dataset and online interaction (Appendix F).",
               LABELS, (3, 5), True),
)

# The queue: the campaigns in the order leases run them, the most value per GPU-minute first:
# Table 1's random rows (where GCQL differs most from the baselines), Table 1's other rows, the
# figures from the cheapest to the dearest by their planned GPU-hours with no run done (ties in
# the paper's order; tests/test_paper.py checks it against the planner; fig2 plans nothing, its
# cells are Table 1's), and last AWAC's column of Table 1, which the paper took from AWAC's own
# paper at 500K steps.
QUEUE = ("table1_random", "table1", "fig2", "fig9", "fig7", "fig10", "fig3", "fig6", "fig5",
         "fig8", "table1_awac")
