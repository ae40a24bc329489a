"""Experiment tracking: observers that stream a run's scalars to TensorBoard and MLflow (docs/tracking.md)."""
