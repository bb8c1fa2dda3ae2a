# Stage 2 of the recipe of the shipped default depth model (vo/models/depth.onnx, see
# vo/models/MODEL_CARD.md): "Ours (Pose-CNN + DDVO)" of the paper's section 5.1. It fine-tunes the
# stage-1 model (training/configs/default_model.yaml, the "posecnn" configuration) with DDVO
# initialised by its frozen Pose-CNN, on the same worlds. tests/test_default_model.py checks that
# this file gives exactly the training config stored in the shipped model.
#
#   vo-train --config training/configs/default_model.yaml --out runs/default_model
#   vo-train --config training/configs/default_model_finetune.yaml --out runs/default_model_finetune
#   vo-export runs/default_model_finetune/checkpoints/step_00007000.pt --out vo/models/depth.onnx
data:
  source: synthetic               # the same worlds as stage 1 (rendered on first use)
  root: ""
  eigen_test_split: ""
  sequences: ["50", "51", "52", "53", "54", "55", "56", "57", "58", "59", "60", "61", "62", "63",
              "65", "66", "67", "68", "69", "70", "71", "72", "73", "74", "75", "76", "77", "78", "79", "80"]
  cameras: [2, 3]
  synth_frames: 200
  height: 64
  width: 208
  flip: true
  val_sequence: "64"
  val_frames: 40
model:
  pose: hybrid                    # Pose-CNN initialises DDVO
  init_checkpoint: runs/default_model/checkpoints/step_00018000.pt   # stage 1's last checkpoint
  freeze_pose_net: true           # the Pose-CNN is not trained (paper section 5.1)
  width: 0.25
  pose_width: 0.5
  ddvo:
    levels: 1                     # finest scale only: the Pose-CNN already gives a rough pose
    iterations: 10
loss:
  normalize: true
  normalization: image
  smoothness_weight: 0.01
optim:
  lr: 5.0e-5                      # Adam, constant: a sixth of stage 1's, above its final 3e-5
  betas: [0.9, 0.999]
schedule:
  batch_size: 4
  steps: 7000                     # ~2.4 epochs (the paper fine-tunes for 2); about 1.2 h on 2 CPU cores
  checkpoint_every: 500
  keep_checkpoints: 30
  validate_every: 1000
  threads: 2
