"""Compatibility name: the geodesy helpers moved to :mod:`navigation._geo`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation._geo` (the same module object), so every old import,
attribute and monkeypatch keeps working.

The project's own code imports ``navigation`` directly: the alias is installed when this
module is first imported, which must not happen in two threads at once (a thread that
waits on that first import gets the module before the swap).
"""

import sys

import navigation._geo

sys.modules[__name__] = navigation._geo
