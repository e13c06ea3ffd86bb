"""CHID: the Common Household Item Dataset of before/after push pairs, made in PyBullet.

``import chid`` is light; ``chid.PushPairs`` and ``chid.PairBatches`` (which need torch) are
imported on first use.
"""
__version__ = "0.1.0"

__all__ = ["PushPairs", "PairBatches", "pair_metadata", "Workspace", "GenerateConfig"]


def __getattr__(name):
    if name in ("PushPairs", "PairBatches"):
        from chid import dataset
        return getattr(dataset, name)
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
