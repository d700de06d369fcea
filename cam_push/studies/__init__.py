"""The studies: runs of the simulator from validated configs, and the results they write.

* ``config``: validated run configs and their ``--set`` overrides.
* ``simulate``: one closed-loop run (``cam-push simulate``).
* ``sweep_config``: the sweep schema and its expansion into rollouts.
* ``sweep``: the resumable sweep run and its table (``cam-push sweep``).
* ``chunks``: how a sweep's rollouts are cut into compiled batches, and how one runs.
* ``ray_backend``: sweep chunks as Ray tasks (``cam-push sweep --backend ray``).
* ``region``: stability regions: the largest recoverable impulse per push direction.
* ``search``: the bracket update shared by the impulse searches of ``region`` and ``gradients``.
* ``gradients``: margin gradients, finite differences, the boundary gradient (``cam-push grad``).
* ``tune``: Adam and random search over the design parameters (``cam-push tune``).
* ``reproduce``: the paper's Fig. 3 and experiments #1, #2 (``cam-push reproduce``).
* ``outdir``: a run's output folder: checks, lock, interrupts.
* ``provenance``: what computed a result (code, libraries, precision, device).
* ``files``: result files: atomic writes, strict JSON, parquet with units and metadata.
"""
