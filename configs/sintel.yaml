# Stage 2: unsupervised training on Sintel (clean + final) at 448x1024 from the chairs checkpoint, learning rate
# 1e-4 halving every 20k steps down to 1e-8. Train on 'training' and evaluate on it (the paper's "train" rows,
# braces in Table I), or train on 'test' and evaluate on 'training' (its "test" rows).
#   nccflow train --config configs/sintel.yaml --set data.train=sintel:/data/Sintel:test \
#                 --set data.val=sintel-clean:/data/Sintel:training --set init_from=runs/chairs/checkpoints/best.pt
preset: sintel
init_from: runs/chairs/checkpoints/best.pt
optim:
  steps: 75000
  decay_every: 20000
out_dir: runs/sintel
