# Stage 2 of the real + synthetic recipe: "Ours (Pose-CNN + DDVO)" fine-tuning of stage 1
# (default_model_real.yaml) on the same mix of synthetic worlds and the real KITTI raw drive, with
# the same augmentation; see stage 1's comments for the data, the weighting and what is kept out.
#
#   vo-train --config training/configs/default_model_real_finetune.yaml --out runs/default_model_real_finetune
#   vo-export runs/default_model_real_finetune/checkpoints/step_00001000.pt --out vo/models/depth_real.onnx
data:
  source: synthetic
  root: ""
  eigen_test_split: ""
  sequences: ["50", "51", "52", "53", "54", "55", "56", "57", "58", "59", "60", "61", "62", "63",
              "65", "66", "67", "68", "69", "70", "71", "72", "73", "74", "75", "76", "77", "78", "79", "80"]
  cameras: [2, 3]
  synth_frames: 200
  synth_look: varied
  height: 64
  width: 208
  flip: true
  val_sequence: "64"
  val_frames: 40
mix:
  source: kitti_raw
  root: ../shared/data/kitti_raw
  eigen_test_split: ../shared/data/splits/eigen_test_files.txt
  cameras: [2]
  share: 0.3
augment:
  enabled: true
  jitter_probability: 0.5
  brightness: 0.2
  contrast: 0.2
  saturation: 0.2
  hue: 0.1
  grey_probability: 0.25
model:
  pose: hybrid
  init_checkpoint: runs/default_model_real/checkpoints/step_00012000.pt   # stage 1's last checkpoint
  freeze_pose_net: true
  width: 0.25
  pose_width: 0.5
  ddvo:
    levels: 1
    iterations: 10
loss:
  normalize: true
  normalization: image
  smoothness_weight: 0.01
optim:
  lr: 5.0e-5
  betas: [0.9, 0.999]
schedule:
  batch_size: 4
  steps: 1000                     # what vo/models/depth_real.onnx got (9.5 min at 0.57 s/step on 2 cores); the synthetic-only recipe gained most in its first 3000
  checkpoint_every: 500
  keep_checkpoints: 30
  validate_every: 1000
  threads: 2
