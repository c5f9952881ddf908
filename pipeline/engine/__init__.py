"""The engine: manifests, planning and cache keys, execution of one item, scheduling (the only
code that imports dask), whole runs and their records, the state database."""
