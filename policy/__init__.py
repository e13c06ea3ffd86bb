"""The push-and-grasp decision layer (paper sections III-A to III-C) on chid scenes and PR-Net:
environment, grasp primitive, action masks, PolicyNMS, rewards, baselines, the evaluation protocol."""
