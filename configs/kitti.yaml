# KITTI: unsupervised training on the KITTI 2015 multi-view frames at 640x640 from the chairs checkpoint, UFlow's
# KITTI loss settings (second-order smoothness 2, 'brox' occlusion), evaluation on KITTI 2015 training.
#   nccflow train --config configs/kitti.yaml --set data.train=kitti-multiview:/data/KITTI2015_multiview:training \
#                 --set data.val=kitti2015:/data/KITTI2015:training
preset: kitti
init_from: runs/chairs/checkpoints/best.pt
loss:
  occlusion_after_steps: 2000   # guards the all-occluded degenerate solution of 'brox' early in training
optim:
  steps: 75000
  decay_every: 20000
out_dir: runs/kitti
