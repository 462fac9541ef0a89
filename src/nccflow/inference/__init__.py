"""Inference: the estimator that runs a network on pairs of any size (``estimator``), guarded adaptation to a
clip (``adapt``), the shipped models' entries (``shipped``), flow files for a user's images and videos
(``infer``), collections (``corpus``, ``corpus_ray``) and ONNX / TorchScript export (``export``). Imports
``core``, ``losses``, ``models``, ``data`` and ``evaluation`` (``docs/architecture.md``).
"""
