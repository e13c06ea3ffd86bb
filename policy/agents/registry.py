"""Every agent by name (``policy-eval --policy NAME``): where a new agent is registered.

The scripted agents are imported with this module; a learned one is named by ``"module:Class"``
and imported when it is made, so that the scripted agents run without torch.
"""
from __future__ import annotations

from importlib import import_module

from policy.agents.base import Policy
from policy.agents.scripted import GraspOnly, RandomPusher, SeparationHeuristic

SCRIPTED = {p.name: p for p in (GraspOnly, RandomPusher, SeparationHeuristic)}
LEARNED = {"dqn": "policy.agents.learned:DQNPolicy"}     # built from a checkpoint
NAMES = tuple(sorted((*SCRIPTED, *LEARNED)))


def agent_class(name: str) -> type[Policy]:
    """The class registered as ``name``; ValueError listing the names for an unknown one."""
    if name in SCRIPTED:
        return SCRIPTED[name]
    if name not in LEARNED:
        raise ValueError(f"unknown policy {name!r}; choose from {list(NAMES)}")
    module, cls = LEARNED[name].split(":")
    return getattr(import_module(module), cls)


def make_policy(name: str, **kw) -> Policy:
    """The registered policy called ``name``, scripted or learned (``dqn`` takes
    ``checkpoint=PATH``, default the shipped weights)."""
    return agent_class(name)(**kw)
