"""Scale-out on Dask distributed: ``damagemap run PHOTOS --out OUT --cluster local[:N]`` or
``--scheduler tcp://HOST:8786``.

:mod:`.plan` holds the units of work (detect parts, SfM tiles) and what a worker runs for
them; :mod:`.run` the driver. Without either option ``run`` never imports this package's
Dask parts. Deployment (SLURM, Kubernetes, shared storage): ``docs/cluster.md``.
"""
