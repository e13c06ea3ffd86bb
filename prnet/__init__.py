"""PR-Net, the pushing reward network (paper section III-C), trained on CHID pairs.

``prnet.PRNet``, ``prnet.PRNetConfig``, ``prnet.prepare`` and ``prnet.PushReward`` import torch
when first used, so that torch-free modules of the package (:mod:`prnet.reward_values`) can be
imported without it.
"""
__all__ = ["PRNet", "PRNetConfig", "PushReward", "prepare"]

_HOMES = {"PRNet": "prnet.model", "PRNetConfig": "prnet.model", "prepare": "prnet.model",
          "PushReward": "prnet.reward"}


def __getattr__(name):
    if name not in _HOMES:
        raise AttributeError(f"module 'prnet' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(_HOMES[name]), name)
