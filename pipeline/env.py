"""Compatibility name: the paper's action space and the navigation environment moved to :mod:`navigation.env`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation.env` (the same module object), so every old import,
attribute and monkeypatch keeps working.
"""

import sys

import navigation.env

sys.modules[__name__] = navigation.env
