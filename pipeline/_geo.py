"""Compatibility name: the geodesy helpers moved to :mod:`navigation._geo`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation._geo` (the same module object), so every old import,
attribute and monkeypatch keeps working.
"""

import sys

import navigation._geo

sys.modules[__name__] = navigation._geo
