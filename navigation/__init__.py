"""The model side of Talk2Nav: read a release, move in it, score trajectories.

``pipeline`` produces releases; ``navigation`` consumes them, and imports
nothing from ``pipeline``, ``ranking`` or ``annotation_ui`` (so a model author
needs numpy, pandas, pyarrow, numba and, for the ``Dataset``, torch; no flask,
boto3 or OSM tooling). Modules:

- :mod:`navigation.release`: ``load_release``, ``Release``, ``RouteRecord`` ...;
  ``NavigationDataset`` and ``collate_routes`` (torch, imported on first use,
  from :mod:`navigation.dataset`).
- :mod:`navigation.graph`: the ``Graph``, the project's one street graph (CSR
  arrays); the routes stage plans on it, the environment moves on it, the
  evaluator scores on it and the app's follow task walks on it.
- :mod:`navigation.env`: the paper's nine actions (``GraphEnv``), the gym-style
  ``NavEnv`` over a release's levels, the random-walk baseline (``Graph`` is
  importable from here too).
- :mod:`navigation.evaluate`: SPL, NE, SR, TC, SPD, SED, nDTW, SDTW (``Scores``,
  ``evaluate_release``) and the CLI ``python -m navigation evaluate``.
- :mod:`navigation.memory`, :mod:`navigation.projection`: the memory image and
  the panorama views of an observation; :mod:`navigation._navkernels`: the
  numba kernels (A*, Dijkstra, moves, DTW) and their one binary heap.

The old names (``navigation.env``, ``navigation.evaluate``, ``navigation.release``,
``python -m pipeline evaluate``) still work: they are these modules.
Importing this package is cheap: it imports no submodule.
"""
