"""The command line (``main``: ``nccflow train | eval | infer | corpus | adapt | export | submit | synth | demo``)
and the built-in demonstration (``demo``). The top layer: nothing imports it (``docs/architecture.md``).
"""
