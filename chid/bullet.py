"""The toolkit's one way to import PyBullet: without the build-time banner its C module prints.

:mod:`chid.sim` imports it at module level; mesh processing (:func:`chid.meshes.convex_decomposition`)
only when a user mesh needs V-HACD, so that catalogues of convex meshes never load PyBullet.
"""
from __future__ import annotations

import functools
import os


@functools.cache
def import_pybullet():
    """The ``pybullet`` module, imported with stdout and stderr silenced at the file-descriptor
    level (the banner comes from C, past Python's ``sys.stdout``)."""
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        import pybullet
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)
    return pybullet
