"""What the rows mean: the paper's analytic bounds, the empirical classes, the theorem's per-run
verdicts, the comparison, the audit, the falsifier, refinement, PID tuning and energy."""
