"""The ranking stages' command lines, light to import: ``python -m pipeline pairs | simulate-rank | ranker``.

Each module defines a stage's options (``add_arguments``) and, in ``run``, loads
the stage's implementation (``ranking.pairs``, ``ranking.simulate``,
``ranking.train``) and hands it the parsed arguments, so ``--help`` loads
none of the stage code, nor numpy, pandas or torch. Defaults come from
:mod:`ranking.config`.
"""
