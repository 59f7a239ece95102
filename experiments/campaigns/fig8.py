"""Figure 8 (Appendix D, extra experiments on TD3+BC): TD3+BC without state normalization
(td3bc: one buffer, W = 1) and TD3BCGC (td3bc_gc: the greedy-conservative weight W on the
behaviour-cloning term and the online-offline buffer) "across three random seeds on tasks:
random-v0, medium-v0 and medium-replay-v0" of the three envs, "without any fine-tuning": section
5.1's schedule (100K offline updates, then 90 x {1K env steps, 10K updates}).

TD3BCGC's p is not in the paper's text; the preset's 0.1 comes from a third-party
re-implementation (adaptive_q/config.py, BUILD.md "Hyper-parameters").
"""

ENVS = ("walker2d", "hopper", "halfcheetah")


def get_config():
  return dict(
      tasks=[f"{env}_{kind}" for env in ENVS for kind in ("random", "medium", "medium_replay")],
      algos=["td3bc", "td3bc_gc"],
      seeds=3,
      profile="paper",
      overrides={},
  )
