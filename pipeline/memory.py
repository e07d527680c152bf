"""Compatibility name: the ground-truth memory images (the export writes them, the environment renders them) moved to :mod:`navigation.memory`.

``navigation`` is the model-side package (it imports nothing from ``pipeline``).
This module *is* :mod:`navigation.memory` (the same module object), so every old import,
attribute and monkeypatch keeps working.

The project's own code imports ``navigation`` directly: the alias is installed when this
module is first imported, which must not happen in two threads at once (a thread that
waits on that first import gets the module before the swap).
"""

import sys

import navigation.memory

sys.modules[__name__] = navigation.memory
