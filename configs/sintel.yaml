# Stage 2 on Sintel (clean + final) from the chairs checkpoint: pairs resized to 448x1024, up-down flips,
# the paper's schedule (1e-4, halving every 2e5 steps after 3e5, down to 1e-8; 4e6 steps as in the authors'
# code), self-supervision from step 1e5 with a 1e5-step ramp, validation on the whole of Sintel clean and final
# with one best checkpoint each. Train on 'training' and evaluate on it (the paper's braced "train" rows), or
# train on 'test' and evaluate on 'training' (its "test" rows).
#   nccflow train --config configs/sintel.yaml --set data.train=sintel:/data/Sintel:test \
#                 --set data.val=sintel-clean:/data/Sintel:training+sintel-final:/data/Sintel:training \
#                 --set init_from=runs/chairs/checkpoints/best.pt
# The preset is the recipe, init_from included: a key added here sets only what differs from it
# (tests/test_config.py checks).
preset: sintel
