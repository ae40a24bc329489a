"""Experiment suites: methods x seeds on shared settings, run as `modfl train` subprocesses (docs/experiments.md)."""
