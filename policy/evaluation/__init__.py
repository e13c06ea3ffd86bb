"""Evaluation: the paper's protocol (Tables I-II), its runner, on-policy recording, results tables
and plots."""
