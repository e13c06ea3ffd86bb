"""Hand-made depth-state-maps with known answers, for the mask, PolicyNMS, grasp and agent tests."""
import numpy as np

from chid.workspace import Workspace

WS = Workspace()
S = WS.size        # 224 px, 3.5 mm per pixel


def heightmap(*blocks, h=0.05):
    """(S, S) heights in meters with rectangular blocks (r0, r1, c0, c1), rows and cols exclusive
    at the end."""
    d = np.zeros((S, S), np.float32)
    for r0, r1, c0, c1 in blocks:
        d[r0:r1, c0:c1] = h
    return d
