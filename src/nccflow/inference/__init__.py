"""Inference: the settings as named stages (``settings``, with the candidate registry ``candidates``), the estimator
that runs them on pairs of any size (``estimator``), the per-pixel choice (``choice``), the classical candidates
(``classical``) and the refinement (``refinement``), guarded adaptation to a clip (``adapt``), the shipped models'
entries (``shipped``), flow files for a user's images and videos (``infer``), collections (``corpus``,
``corpus_run``, ``corpus_ray``) and ONNX / torch.export / TorchScript export (``export``). Imports ``core``,
``losses``, ``models``, ``data`` and ``evaluation`` (``docs/architecture.md``).
"""
