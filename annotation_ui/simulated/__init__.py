"""The labelled simulated crowd: stand-in describers and followers for the offline demo and the tests.

It stands in for people where none can be reached (``make demo``, the load test),
and arrives on the app's ``simulated`` crowd platform
(:mod:`annotation_ui.platforms.simulated`, on only with ``SIMULATED_CROWD``), so
everything it writes says ``source = "simulated"`` and ``platform = "simulated"``.
It is never shown to real workers.

- ``describer``: route descriptions from OSM facts, in a worker's own words (``describe_route``);
- ``scene``: what stands around a node, read from the region's graph (``load_facts``, ``things_near``);
- ``wording``: a worker's writing habits and the phrase banks they draw from (``WorkerStyle``);
- ``client``: the HTML-reading HTTP worker session (``SimWorker``, ``parse_page``);
- ``follower``: the stand-in follower that walks follow tasks (``SimFollower``);
- ``runner``: the crowd passes (``run_simulated_crowd``, ``run_simulated_followers``,
  ``app_oracle``, ``simulated_records``, the pass through an in-process app);
- ``__main__``: the command line, ``python -m annotation_ui.simulated``.

The package imports none of them here, so the command line's ``--help`` stays light.
"""
