"""Evaluation: benchmark metrics over datasets with ground truth and label-free figures on footage without it
(``evaluate``), the label-free figures themselves (``labelfree``), result tables (``reports``) and test-server
submissions (``submission``). Imports ``core``, ``losses`` and ``data``; an estimator is passed in, never imported
(``docs/architecture.md``).
"""
