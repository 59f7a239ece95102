"""Figure 9 (Appendix E, extra experiments on OFF2ON, Lee et al. 2021): OFF2ON against GCQL
"across four random seeds on tasks: random-v0, medium-v0, medium-expert-v0 and medium-replay-v0"
of the three envs. "All the hyper-parameters follow the default setting except the online
interaction steps": OFF2ON's own defaults (the off2on preset: UTD 1, its SAC learning rate) with
90K online steps, as GCQL's.

The paper fine-tunes the CQL agents pre-trained by OFF2ON's author; the off2on preset pre-trains
its own (GCQL's learner with the penalty, T_initial 100K; adaptive_q/agents/off2on.py says why).

GCQL's cells are Table 1's runs of these tasks (seeds 0-3 of its 5), read from table1 (`reuse`).
"""

ENVS = ("walker2d", "hopper", "halfcheetah")


def get_config():
  return dict(
      tasks=[f"{env}_{kind}" for env in ENVS
             for kind in ("random", "medium", "medium_expert", "medium_replay")],
      algos=["gcql", "off2on"],
      seeds=4,
      profile="paper",
      overrides={},
      reuse=["table1"],
  )
