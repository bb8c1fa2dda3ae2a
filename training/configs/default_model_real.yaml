# Stage 1 of the real + synthetic recipe (issue 13): the shipped model's recipe
# (default_model.yaml: "posecnn", 30 synthetic worlds, 208x64, width 0.25) with the real KITTI raw
# drive of ../shared/data/kitti_raw mixed into every epoch and photometric augmentation of the
# networks' input. Stage 2 (default_model_real_finetune.yaml) fine-tunes it with DDVO. Run from the
# repository root (the mix's paths are relative to it):
#
#   vo-train --config training/configs/default_model_real.yaml --out runs/default_model_real
#   vo-train --config training/configs/default_model_real_finetune.yaml --out runs/default_model_real_finetune
#   vo-export runs/default_model_real_finetune/checkpoints/step_00001000.pt --out vo/models/depth_real.onnx
#
# Kept out of training, because they are the real evaluation: KITTI odometry 06
# (../shared/data/kitti, SGBM stereo reference) and ../shared/data/kitti_object (LiDAR). The other
# real clip, ../shared/data/video/kitti_raw_2011_09_26_91f, is left out too, as unseen footage for
# vo-run --video and vo-adapt. tests/test_real_recipe.py checks all three.
#
# Weighting: mix.share 0.3, i.e. the 266 real triplets (268 frames, none static; camera 02 only, the drive has no
# image_03) are repeated about 19 times per epoch beside the 11,880 synthetic ones, so about 30 % of
# the samples (1.2 of every batch of 4) are real. Why 0.3:
# - the synthetic worlds are what teaches geometry: 60 clips of varied streets with exact
#   calibration, no moving objects and no exposure changes, the cleanest signal for the
#   self-supervised loss; they stay the majority so the network keeps learning shapes, not one street;
# - the real drive is what teaches real images (sensor noise, real textures and lighting, which the
#   shipped model never saw and on which it is no better than a constant depth, docs/evaluation.md),
#   so it needs far more than its natural 2 % of the triplets;
# - but it is one residential street: at 30 % each real triplet is seen about 54 times in the 12,000
#   steps (about 27 per flip direction), against about 3 times for a synthetic one. More would let the
#   2 M-parameter network memorise those 266 depth maps; the augmentation (colour jitter, grey,
#   flips) makes the repeats less alike.
# With more real video (the full KITTI raw Eigen training split) the share should follow the data
# (its natural proportion, or 0.5), not stay at 0.3.
data:
  source: synthetic
  root: ""
  eigen_test_split: ""
  sequences: ["50", "51", "52", "53", "54", "55", "56", "57", "58", "59", "60", "61", "62", "63",
              "65", "66", "67", "68", "69", "70", "71", "72", "73", "74", "75", "76", "77", "78", "79", "80"]
  cameras: [2, 3]
  synth_frames: 200
  synth_look: varied              # textures, colours, sun, sky, camera noise/blur/vignetting drawn per world (vo-synth --look varied): geometry, not one renderer's look
  height: 64
  width: 208
  flip: true
  val_sequence: "64"              # synthetic validation; the real figures come from vo-eval-depth after training
  val_frames: 40
mix:
  source: kitti_raw
  root: ../shared/data/kitti_raw                       # 2011_09_26/2011_09_26_drive_0095_sync, 621x187
  eigen_test_split: ../shared/data/splits/eigen_test_files.txt   # its drives are excluded (0095 is not one)
  cameras: [2]
  share: 0.3
augment:
  enabled: true                   # the networks see augmented frames, the loss the original ones
  jitter_probability: 0.5         # monodepth2's colour jitter
  brightness: 0.2
  contrast: 0.2
  saturation: 0.2
  hue: 0.1
  grey_probability: 0.25          # KITTI odometry cameras 0/1 are grey: a quarter of the triplets are seen grey
model:
  pose: posecnn
  width: 0.25
  pose_width: 0.5
loss:
  normalize: true
  normalization: image
  smoothness_weight: 0.01
optim:
  lr: 3.0e-4
  betas: [0.9, 0.999]
  lr_decay_at: 0.75
  lr_decay_factor: 0.1
schedule:
  batch_size: 4
  steps: 12000                    # about 65 min at 0.32 s/step on 2 cores: one session
  checkpoint_every: 1000
  keep_checkpoints: 30
  validate_every: 2000
  threads: 2
