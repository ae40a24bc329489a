"""The grasp-pose-detection task: GraspNet-1Billion data, synthetic benchmark, geometry and evaluation.

Submodules are imported on demand; importing `modfl.grasp` itself stays cheap (no open3d, no torch).
"""
