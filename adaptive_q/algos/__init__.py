"""Update rules other than GCQL's, registered by the name `AgentConfig.learner` uses.

  td3bc   TD3+BC and TD3BCGC (Appendix D)          adaptive_q.algos.td3bc
  awac    AWAC, offline then online                adaptive_q.algos.awac
  off2on  Off2On's balanced replay over GCQL       adaptive_q.algos.off2on
REDQ from scratch (Appendix F) is GCQL's learner with W = 0: the `redq_online` preset.
"""
from adaptive_q.algos.awac import AWACLearner
from adaptive_q.algos.off2on import Off2OnLearner
from adaptive_q.algos.td3bc import TD3BCLearner

LEARNERS = {"td3bc": TD3BCLearner, "awac": AWACLearner, "off2on": Off2OnLearner}
