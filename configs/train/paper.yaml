# DROID's published recipe (the STVO paper trains the same way): TartanAir, 384x512 crops,
# 7-frame clips, 15 update iterations, 250k steps, batch 1 per GPU on 4 GPUs:
#   torchrun --nproc_per_node=4 -m stvo_map.cli train --config configs/train/paper.yaml
data:
  occlusion_tol: 0.0        # DROID's flow loss has no occlusion test
  roots: [datasets/TartanAir]   # the TartanAir training set (env/Easy|Hard/Pxxx folders)
  synthetic_scenes: 0
  val_scenes: 2
  image_size: [384, 512]
  clip_frames: 7
  max_edges: 24
  edge_radius: 2
model:
  tpm: true
  sam: true
  iters: 15
  no_grad_iters: 0
optim:
  steps: 250000
  lr: 2.5e-4
  weight_decay: 1.0e-5
  pct_start: 0.01
  clip: 2.5
  amp: true
run:
  out: runs/train_paper
  device: auto
  threads: 4
  save_every: 1000
  val_every: 5000
