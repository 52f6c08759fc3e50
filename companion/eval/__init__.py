"""Trajectory I/O and accuracy metrics (pure core; plots and the CLI live in companion.tools.eval)."""
