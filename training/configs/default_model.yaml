# Stage 1 of the recipe of the shipped default depth model (vo/models/depth.onnx, see
# vo/models/MODEL_CARD.md): the "posecnn" configuration (Pose-CNN + inverse-depth normalisation,
# paper section 5.1) on rendered synthetic worlds, sized for a 2-core CPU. Stage 2
# (default_model_finetune.yaml) fine-tunes its last checkpoint with DDVO. tests/test_default_model.py
# checks stage 2's file against the config stored in the shipped model, and that this one has its
# data, network widths and the step of the checkpoint stage 2 starts from.
#
#   vo-train --config training/configs/default_model.yaml --out runs/default_model
#   vo-train --config training/configs/default_model_finetune.yaml --out runs/default_model_finetune
#   vo-export runs/default_model_finetune/checkpoints/step_00007000.pt --out vo/models/depth.onnx
data:
  source: synthetic               # rendered on first use into $VO_CACHE_DIR/synthetic (~/.cache/ddvo-vo/synthetic)
  root: ""
  eigen_test_split: ""
  # training worlds: 30 of the ids 50-99 (00-09 are the evaluation and demo worlds; 64 is held out for validation)
  sequences: ["50", "51", "52", "53", "54", "55", "56", "57", "58", "59", "60", "61", "62", "63",
              "65", "66", "67", "68", "69", "70", "71", "72", "73", "74", "75", "76", "77", "78", "79", "80"]
  cameras: [2, 3]                 # both colour cameras, each a monocular clip (60 clips, 11880 triplets)
  synth_frames: 200
  height: 64                      # 208x64: a quarter of the paper's pixels, ~6x faster steps on a CPU
  width: 208
  flip: true
  val_sequence: "64"
  val_frames: 40
model:
  pose: posecnn
  width: 0.25                     # 1.98 M parameters (the paper's width 1: 31.6 M)
  pose_width: 0.5
loss:
  normalize: true                 # eta of eq. 7, per image
  normalization: image
  smoothness_weight: 0.01
optim:
  lr: 3.0e-4                      # Adam; the paper's 1e-4 learns too slowly for a CPU budget
  betas: [0.9, 0.999]
  lr_decay_at: 0.75               # x0.1 for the last quarter (monodepth2's step schedule)
  lr_decay_factor: 0.1
schedule:
  batch_size: 4
  steps: 18000                    # ~6 epochs; about 1.6 h on 2 CPU cores
  checkpoint_every: 1000
  keep_checkpoints: 30
  validate_every: 2000
  threads: 2
