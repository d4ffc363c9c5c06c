"""Evaluation against ground truth: ``readers`` (the ground-truth formats) and ``metrics``
(alignment, pose errors, AUC), used by ``sfm evaluate`` and ``scripts/bench.py``."""
