"""The push-and-grasp decision layer (paper sections III-A to IV) on chid scenes and PR-Net, in
rooms by role; each imports only the rooms before it:

- ``policy.task``: the MDP (actions, PushGraspEnv, the grasp, masks of eq. 1, PolicyNMS of
  eqs. 2-4, rewards of eqs. 8-9, scene files);
- ``policy.config``: the learned policy's configs and presets;
- ``policy.nets``: Action-PNet / Action-GNet, SeparationNet, checkpoints, the shipped weights;
- ``policy.agents``: the Policy interface, scripted and learned agents, the registry;
- ``policy.evaluation``: the protocol (Tables I-II), its runner, recording, results;
- ``policy.learning``: replay, the DQN update, the trainer, the stop's fit;
- ``policy.release``: exports and model cards of the shipped weights.
"""
