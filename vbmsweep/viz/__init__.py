"""Figures as matplotlib Figure objects (the caller picks the backend and saves them): the paper's
figures, sweep maps, run plots; and the per-dataset report."""
