"""Compatibility name: the numba kernels of the environment and the evaluator moved to :mod:`navigation._navkernels`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation._navkernels` (the same module object), so every old import,
attribute and monkeypatch keeps working.
"""

import sys

import navigation._navkernels

sys.modules[__name__] = navigation._navkernels
