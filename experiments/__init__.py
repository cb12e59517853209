"""Experiment scripts: one per paper figure or claim (`python -m experiments.reproduce`)."""
