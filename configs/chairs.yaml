# Stage 1 of the paper's protocol (Section V-A): unsupervised pre-training on FlyingChairs at 384x512,
# Adam (0.9, 0.999), constant learning rate 1e-4, batch 1, UFlow's chairs loss settings
# (first-order smoothness 4, 'wang' occlusion), the NccFlow losses at 0.01, self-supervision in the second half.
#   nccflow train --config configs/chairs.yaml --set data.train=chairs:/data/FlyingChairs_release:train \
#                 --set data.val=chairs:/data/FlyingChairs_release:val
preset: chairs
optim:
  steps: 75000
loss:
  non_intersection: 0.01
  non_blocking: 0.01
  penalty: paper
out_dir: runs/chairs
