"""Placement quality: the paper's Table 1 scores, from the world's truth or from an inspection scan."""
