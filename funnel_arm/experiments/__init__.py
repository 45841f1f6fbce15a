"""The studies of the benchmark: evaluation, comparison, robustness, training sweeps and their statistics, the
oracle, the attacks and the tuning, with the executor that runs their jobs on local processes or Ray."""
