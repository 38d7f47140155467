"""Model studies: the paper's results, sweeps, PI tuning, the mechanism report, the fault matrix."""
