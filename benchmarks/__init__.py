"""Benchmarks of the simulator and its QP solvers: plain scripts, run from the repository root
as ``python benchmarks/NAME.py ...`` (``--help`` for each), outside the installed package, as
they use development dependencies (qpsolvers, jaxopt: ``pip install -e .[dev]``).

``qp_bench.py`` (QP throughput and accuracy against jaxopt and qpsolvers), ``qp_probe.py``
(stage timings and A/B runs of the QP settings), ``rollout_bench.py`` (bare MJX against the
closed loop), ``region_bench.py`` (time to a stability map), ``grad_bench.py`` (forward-mode
gradient cost), ``profile_bench.py`` (the stages of a closed-loop tick); ``controller_qp.py``
holds the closed-loop benchmarks' QP options. Importable as ``benchmarks.NAME`` (the tests of
the benchmarks, tests/test_bench.py).
"""
