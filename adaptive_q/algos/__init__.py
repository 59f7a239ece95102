"""Update rules other than GCQL's, registered by the name `AgentConfig.learner` uses.

  cql     CQL as its authors' D4RL MuJoCo code runs it  adaptive_q.algos.cql
  td3bc   TD3+BC and TD3BCGC (Appendix D)               adaptive_q.algos.td3bc
  awac    AWAC, offline then online                     adaptive_q.algos.awac
  off2on  Off2On's balanced replay over GCQL            adaptive_q.algos.off2on
REDQ from scratch (Appendix F) is GCQL's learner with W = 0 and REDQ's conventions (policy delay,
pre-update critics for the actor, log-std floor; the loop's random warm-up): the `redq_online`
preset.
"""
from adaptive_q.algos.awac import AWACLearner
from adaptive_q.algos.cql import CQLLearner
from adaptive_q.algos.off2on import Off2OnLearner
from adaptive_q.algos.td3bc import TD3BCLearner

LEARNERS = {"cql": CQLLearner, "td3bc": TD3BCLearner, "awac": AWACLearner, "off2on": Off2OnLearner}
