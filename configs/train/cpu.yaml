# The CPU recipe (2 cores, one torch thread for training): DROID's losses, optimiser and
# augmentation at a scale one core can run (see docs/training.md for what each choice costs).
data:
  occlusion_tol: 0.0        # no occlusion test in the flow loss (DROID's): the recipe the shipped weights were trained with
  synthetic_scenes: 48      # rendered once into cache_dir (about 2 s per scene at 120x160)
  synthetic_frames: 64
  synthetic_size: [120, 160]
  val_scenes: 2
  val_clips: 4
  cache_dir: outputs/train_cache
  image_size: [96, 128]     # DROID: 384x512
  clip_frames: 5            # DROID: 7
  max_edges: 14             # DROID: 24
  edge_radius: 2
model:
  tpm: false                # the DROID-VO base; the ablation fine-tunes +TPM / +SAM from it
  sam: false
  iters: 6                  # DROID: 15
  no_grad_iters: 0          # every iteration back-propagated: the VO's motion filter measures the FIRST
                            # update from the identity, which truncated back-propagation leaves untrained
optim:
  steps: 10000
  lr: 2.5e-4
  weight_decay: 1.0e-5
  pct_start: 0.01
  clip: 2.5
  pixel_loss_ref_width: 512 # flow / residual weights x 512/128: DROID's balance of the loss terms at 1/4 of its width
  amp_cpu: true            # bfloat16 encoders + update operator: 1.57x faster steps here (docs/training.md)
run:
  out: runs/train_base
  threads: 1
  save_every: 25
  val_every: 250
  val_iters: 8              # validation clips always run 8 iterations (comparable across recipes)
