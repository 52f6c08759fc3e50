"""Batch evaluation: recordings x estimators x parameter overrides, each cell a replay + eval."""
