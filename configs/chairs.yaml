# Stage 1 of the paper's protocol (Section V-A): unsupervised pre-training on FlyingChairs, UFlow's chairs
# setting (pairs resized to 384x512, 1e6 steps at a constant 1e-4, batch 1, first-order smoothness 4, 'wang'
# occlusion, self-supervision from half of training with a 1e5-step ramp) plus the NccFlow losses at 0.01 in the
# form of the authors' code. docs/recipes.md lists every setting against UFlow's and the authors'.
#   nccflow train --config configs/chairs.yaml --set data.train=chairs:/data/FlyingChairs_release:train \
#                 --set data.val=chairs:/data/FlyingChairs_release:val
# The preset is the recipe: a key added here sets only what differs from it (tests/test_config.py checks).
# For the equations' normalisation of the geometric losses (per unit) instead of the authors' (per hit):
# --set loss.penalty=paper
preset: chairs
