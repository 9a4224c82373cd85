"""The numerical core: the plant and the controllers of docs/MODEL.md, one control period, the
per-period engine and the leap, and the batch front door.  Pure JAX and numpy: no files, no
tables, no plots."""
