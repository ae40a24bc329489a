"""Synthetic GraspNet-1B-format benchmark: object library, labels, cluttered scenes, rendering, writer.

Entry point: `modfl.grasp.synth.generate.prepare_synthetic(cache_dir, preset)`.
"""
