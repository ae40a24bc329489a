"""modfl-visuomotor: a `visuomotor` policy model and the `reach` task it serves (see model.py, task.py, scene.py)."""

__version__ = "0.1.0"
