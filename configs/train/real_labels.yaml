# Second real-frame stage: from the shipped warm-trained checkpoint (configs/train/real_warm.yaml,
# 500 steps), the same recipe with depth labels where ground-truth depth is missing: KITTI 07's
# ground-truth poses with the project's MVS depth kept where multi-view consistent, and the iPhone
# capture's COLMAP poses with its MVS depth (`stvo-map labels`, docs/training.md). The labels are made
# first (outputs/ is not in the repository):
#   stvo-map labels ../shared/data/kitti/sequences/07 --end 160 --out outputs/labels/kitti_07
#   stvo-map labels ../shared/data/captures/iphone_box/images --poses colmap --out outputs/labels/iphone
# Validation frames are never trained on (stvo.train.real_scenes checks the ranges;
# tests/train/test_real_split.py checks the record).
data:
  synthetic_scenes: 48      # the base's synthetic scenes stay in the mix
  synthetic_frames: 64
  synthetic_size: [120, 160]
  val_scenes: 2
  val_clips: 4
  cache_dir: outputs/train_cache
  image_size: [120, 160]    # DROID: 384x512; the evaluation's 160x120 working size (1.33x the step cost of 96x128)
  clip_frames: 5            # DROID: 7
  max_edges: 14             # DROID: 24
  edge_radius: 2
  real_root: ../shared/data # relative to the folder training starts in (the repository root)
  real_val_clips: 4
  real_share: 0.5           # one real clip for every synthetic one: the real frames are few (~270), the synthetic half keeps
                            # the prior of its 10,000 synthetic steps (at 0.75 the synthetic validation EPE rose 0.75 -> 0.78-0.88 px)
  warm_prob: 0.8            # 4 of 5 clips warm (the VO's warm-started updates); 1 of 5 DROID's start keeps that skill
  warm_dis_preset: medium   # the VO's stvo.motion_dis_preset
  occlusion_tol: 0.0        # no occlusion test in the flow loss (DROID's): the recipe the shipped weights were trained with
  real:
    # TartanAir P000: rendered depth + poses; the last 40 % held out
    - {name: tartanair_p000, kind: tartanair, path: tartanair/P000_320x240, train: [0, 60], val: [60, 100]}
    # 7-Scenes: Kinect depth (every 5th frame, re-sampled into the colour camera) + KinectFusion poses; last 40 % held out
    - {name: 7scenes_seq00, kind: tum, path: 7scenes/seq_0000_0399, train: [0, 240], val: [240, 400]}
    # KITTI 07: ground-truth poses, depth labels by the project's MVS kept where multi-view consistent
    # (stvo-map labels, docs/training.md; the folder is relative to the repository root); KITTI 06 entirely held out
    - {name: kitti_07, kind: kitti, path: kitti/sequences/07, train: [0, 160], depth_labels: outputs/labels/kitti_07}
    - {name: kitti_06, kind: kitti, path: kitti/sequences/06, val: [0, 51]}
    # the iPhone capture (no ground truth): COLMAP poses + MVS depth labels kept where multi-view consistent,
    # read entirely from the label folder (stvo-map labels --poses colmap, docs/training.md); training only
    - {name: iphone_box, kind: labels, path: outputs/labels/iphone, train: [0, 64]}
model:
  tpm: true
  sam: true
  iters: 6                  # DROID: 15; all back-propagated (the VO's motion filter uses the first update)
  no_grad_iters: 0
  init: checkpoints/stvo.pth
  freeze: []
optim:
  steps: 400                # about 3.5 CPU s a step at 120x160: the schedule (its decay to 0 included) fits an hour beside other work
  lr: 5.0e-5                # fine-tuning a trained network to a new start state: 1/5 of the synthetic recipe's peak 2.5e-4
                            # (the DROID-state fine-tune at 1e-4 had its lowest real validation EPE at step 100, then rose)
  weight_decay: 1.0e-5
  pct_start: 0.05           # 30 warm-up steps from lr/25 (DROID: 0.01 of 250k, i.e. 2,500): the fresh AdamW moments
                            # need a few dozen steps before full-size updates
  clip: 2.5
  pixel_loss_ref_width: 512 # flow / residual weights x 512/W: DROID's balance of the loss terms
  amp_cpu: true             # bfloat16 encoders + update operator
run:
  out: runs/train_real_labels
  threads: 1
  save_every: 25
  val_every: 100
  val_iters: 8
  progress: true
