"""CHID: the Common Household Item Dataset of before/after push pairs, made in PyBullet.

``import chid`` is light; ``chid.PushPairs`` (which needs torch) is imported on first use.
"""
__version__ = "0.1.0"

__all__ = ["PushPairs", "pair_metadata", "Workspace", "GenerateConfig", "generate"]


def __getattr__(name):
    if name in ("PushPairs", "pair_metadata"):
        from chid import dataset
        return getattr(dataset, name)
    if name == "Workspace":
        from chid.workspace import Workspace
        return Workspace
    if name in ("GenerateConfig", "generate"):
        from chid import generate as _generate
        return getattr(_generate, name)
    raise AttributeError(f"module 'chid' has no attribute {name!r}")
