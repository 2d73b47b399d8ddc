"""Offline measurement.

Benchmarks, metrics, the eval job, plots, the speed benchmark, the demo collection.
"""
