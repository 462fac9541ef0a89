# Stage 2 on the KITTI 2015 multi-view frames (image_2 of training and testing, frames 9-12 left out, as UFlow)
# from the chairs checkpoint: pairs resized to 640x640, UFlow's
# KITTI loss settings (second-order smoothness 2, 'brox' occlusion), the paper's schedule as for Sintel,
# validation on KITTI 2015 training (EPE and Fl, all and non-occluded pixels), best checkpoints by EPE and Fl.
#   nccflow train --config configs/kitti.yaml --set data.train=kitti-multiview:/data/KITTI2015_multiview:all \
#                 --set data.val=kitti2015:/data/KITTI2015:training --set init_from=runs/chairs/checkpoints/best.pt
# The preset is the recipe, init_from included: a key added here sets only what differs from it
# (tests/test_config.py checks).
preset: kitti
