"""The push reward's two values (paper eq. 8), without torch: PR-Net's judgement and the
policy's other push-reward functions map a push to one of them."""
SEPARATION_REWARD = 0.5
AGGREGATION_REWARD = -0.5
