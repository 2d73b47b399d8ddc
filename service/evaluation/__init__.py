"""Offline measurement: benchmarks, metrics, the eval job, plots, the speed benchmark, the demo collection."""
