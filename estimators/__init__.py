"""Uncertainty estimators: one score per environment per step, higher means more uncertain."""
