"""Evaluation: benchmark metrics over datasets with ground truth, label-free figures on footage without it, result
tables and test-server submissions (``evaluate``), and the label-free figures themselves (``labelfree``). Imports
``core``, ``losses``, ``models`` and ``data``; an estimator is passed in, never imported (``docs/architecture.md``).
"""
