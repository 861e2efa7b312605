"""rsdrl evaluation: held-out route sweeps, RMSE tables, camera frames and benchmarks."""
