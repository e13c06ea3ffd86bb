"""PR-Net, the pushing reward network (paper section III-C). Built on :mod:`chid`."""
