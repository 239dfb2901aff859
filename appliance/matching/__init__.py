"""Matching a component footprint to a hole: the paper's two-stage search and the improved search."""
