"""Evaluation as the papers report it: the metrics, BOP results CSV, plots and the papers'
protocols."""
