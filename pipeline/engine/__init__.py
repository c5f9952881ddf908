"""The engine: manifests (``manifests``), stage parameters (``settings``), the manifest fields a
stage reads (``reads``), item identity and output digests (``identity``), planning (``planner``),
execution of one item (``executor``, ``item``: what a stage sees), scheduling (``scheduler``, the
only code that imports dask), whole runs and their records (``runner``), the state database
(``state``)."""
