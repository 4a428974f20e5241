"""Experiments built from training and evaluation: the paper's ablation and comparison tables."""
