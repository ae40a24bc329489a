"""The grasp-pose-detection task: GraspNet-1Billion data, synthetic benchmark, geometry and evaluation.

Submodules are imported on demand; importing `modfl.grasp` itself stays cheap (no open3d, no torch).
"""

# The robot-facing API, resolved on first use so that `import modfl.grasp` stays cheap.
_LAZY = {
    "predict": "modfl.grasp.inference",
    "GraspPredictor": "modfl.grasp.inference",
    "PredictOptions": "modfl.grasp.inference",
    "Prediction": "modfl.grasp.inference",
    "Observation": "modfl.grasp.observation",
    "ImplausibleInputError": "modfl.grasp.observation",
    "depth_from_ros_image": "modfl.grasp.observation",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'modfl.grasp' has no attribute {name!r}")
