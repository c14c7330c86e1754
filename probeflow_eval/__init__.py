"""probeflow-eval: fast flow-matching robot policies, measured on real benchmarks."""

__version__ = "0.1.0"
