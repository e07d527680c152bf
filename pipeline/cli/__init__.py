"""The command line of each producer stage: ``python -m pipeline <stage>`` (see :mod:`pipeline.__main__`).

One light module per stage, exposing ``add_arguments(parser)`` and ``run(args)``.
A module imports only the standard library and light project modules at its top,
so building the parser for ``--help`` loads no stage code; ``run`` imports the
stage's implementation module (``pipeline.osm``, ``pipeline.graph`` ...) when the
stage runs, turns the options into the implementation's typed settings and calls
it. The Makefile's code prerequisites follow that import (``pipeline/_deps.py``).
"""
