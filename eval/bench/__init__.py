"""Benchmarks: the learner's update, memory and loop (``python -m eval.bench``), the env
(``eval.bench.env``), this project's SAC beside brax's, the time to a driving agent, the GPU
plan of parts, the scaling plots and the profiler summary."""
