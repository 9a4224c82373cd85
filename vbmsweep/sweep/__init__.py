"""Sweeps: experiment files, designs, the runner, the dataset store (manifest, verified chunks,
lock), Dask, and the read-only query."""
