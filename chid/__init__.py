"""CHID: the Common Household Item Dataset of before/after push pairs, made in PyBullet.

``import chid`` is light; ``chid.PushPairs`` (which needs torch) is imported on first use.
"""
__version__ = "0.1.0"

__all__ = ["PushPairs", "pair_metadata", "Workspace", "GenerateConfig"]


def __getattr__(name):
    if name == "PushPairs":
        from chid.dataset import PushPairs
        return PushPairs
    if name == "pair_metadata":
        from chid.metadata import pair_metadata
        return pair_metadata
    if name == "Workspace":
        from chid.workspace import Workspace
        return Workspace
    if name == "GenerateConfig":
        from chid.config import GenerateConfig
        return GenerateConfig
    raise AttributeError(f"module 'chid' has no attribute {name!r}")
