# The geometric consistency experiment of docs/training.md ("Geometric consistency of the frames'
# units"; measured 2026-12-25, not adopted): the shipped Depth-CNN (its weights rebuilt from the
# ONNX file) fine-tuned with DDVO poses on ten of its training worlds, with the term on (weight 1)
# or, as the control, off:
#
#   vo-train --config training/configs/consistency_finetune.yaml --out runs/consistency/term
#   vo-train --config training/configs/consistency_finetune.yaml --out runs/consistency/control loss.consistency_weight=0
#   vo-export runs/consistency/term/checkpoints/step_00002000.pt --out term.onnx
data:
  source: synthetic               # rendered on first use into $VO_CACHE_DIR/synthetic
  root: ""
  eigen_test_split: ""
  sequences: ["50", "51", "52", "53", "54", "55", "56", "57", "58", "59"]   # training worlds of the shipped model
  cameras: [2, 3]
  synth_frames: 200
  height: 64                      # the shipped model's input size
  width: 208
  flip: true
  val_sequence: ""
model:
  pose: ddvo                      # the ONNX file holds no Pose-CNN; DDVO needs none
  init_checkpoint: vo/models/depth.onnx
  width: 0.25                     # the shipped model's width
  ddvo:
    levels: 5                     # coarse to fine from the identity
    iterations: 10
loss:
  normalize: true
  normalization: image
  smoothness_weight: 0.01
  consistency_weight: 1.0         # the term; 0 for the control
optim:
  lr: 5.0e-5                      # stage 2's constant rate
  lr_decay_at: 0.0
  scale_anchor_weight: 0.01
schedule:
  batch_size: 4
  steps: 2000                     # 28 min for the two runs side by side on 2 cores, one thread each
  checkpoint_every: 250
  keep_checkpoints: 20
  validate_every: 0
  threads: 1
