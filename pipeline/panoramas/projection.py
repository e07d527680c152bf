"""Compatibility name: panorama re-centring and the four perspective views moved to :mod:`navigation.projection`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation.projection` (the same module object), so every old import,
attribute and monkeypatch keeps working.
"""

import sys

import navigation.projection

sys.modules[__name__] = navigation.projection
