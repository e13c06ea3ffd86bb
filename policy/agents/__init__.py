"""Agents: the Policy interface, the scripted baselines and the learned DQN, by name in
:mod:`policy.agents.registry`."""
