"""Compatibility name: the numba kernels of the environment and the evaluator moved to :mod:`navigation._navkernels`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation._navkernels` (the same module object), so every old import,
attribute and monkeypatch keeps working.

The project's own code imports ``navigation`` directly: the alias is installed when this
module is first imported, which must not happen in two threads at once (a thread that
waits on that first import gets the module before the swap).
"""

import sys

import navigation._navkernels

sys.modules[__name__] = navigation._navkernels
