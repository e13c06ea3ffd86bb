"""PR-Net, the pushing reward network (paper section III-C), trained on CHID pairs."""
from prnet.model import PRNet, PRNetConfig, prepare
from prnet.reward import PushReward

__all__ = ["PRNet", "PRNetConfig", "PushReward", "prepare"]
