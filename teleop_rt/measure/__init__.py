"""Benchmarks behind ``teleop-rt measure <stage>``: figures beside a naive baseline, never timed tests."""
