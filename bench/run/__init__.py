"""Running benchmarks: plans, jobs, the runner, studies, sweeps, timing and reproductions."""
