"""Learning: prioritized replay, the DQN update, the trainer (policy-train) and the stop's fit."""
