"""Release: the shipped weights' export, their self-check and model cards."""
