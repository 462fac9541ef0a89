"""The lowest layer: what every other package uses and which knows nothing of flow learning.

``outputs`` (atomic writes, owned output folders), ``io`` (flow and image files), ``warping`` (backward warping,
flow resizing), ``metrics`` (end-point error and outlier rates), ``viz`` (flow colours and panels), ``precision``
(float32 / bfloat16 layouts), ``devices`` (device names and memory), ``version``. Modules here import only each
other (``docs/architecture.md``).
"""
