"""Compatibility name: the A* kernel (``pipeline.routes`` plans with it) moved to :mod:`navigation._astar`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation._astar` (the same module object), so every old import,
attribute and monkeypatch keeps working.
"""

import sys

import navigation._astar

sys.modules[__name__] = navigation._astar
