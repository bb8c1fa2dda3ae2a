"""Run-time visual odometry on learned depth: data, depth sources, DVO, pose graph, evaluation.

Nothing in this package imports torch.
"""

__version__ = "0.1.0"
