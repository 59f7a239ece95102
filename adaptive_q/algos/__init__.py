"""Update rules other than GCQL's, registered by the name `AgentConfig.learner` uses."""
LEARNERS = {}
