"""The nets: Action-PNet / Action-GNet, SeparationNet, and their weights-only checkpoints."""
