"""The benchmarks behind `taichi-shock bench` and `taichi-shock collide`."""
