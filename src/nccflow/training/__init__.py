"""Training: the typed configuration and its presets (``config``), the training loop (``trainer``), its
deterministic batches (``batches``), run folder (``runfolder``), records (``runlog``) and process group
(``distributed``). Imports every layer below it, never ``cli`` (``docs/architecture.md``).
"""
