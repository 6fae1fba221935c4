"""Experiments over the store: sweep grids, the sweep driver and its workers,
pre-training and best responses."""
