"""Foundations every package shares, importing only the standard library and numpy.

- :mod:`core.io`: atomic writes (temporary file, then rename), JSON lines, SHA-256;
- :mod:`core.errors`: the exception classes a user can act on (``Talk2NavError``);
- :mod:`core.geo`: haversine, bearings, angle differences, a local projection;
- :mod:`core.retry`: the ``Retry-After`` header.

``pipeline``, ``ranking``, ``annotation_ui`` and ``navigation`` all build on it,
and it imports none of them.
"""
