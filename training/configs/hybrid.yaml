# "Ours (Pose-CNN + DDVO)", paper section 5.1: start from a trained posecnn run, keep its
# Pose-CNN fixed as DDVO's initial pose, run DDVO at the finest scale only, fine-tune the
# Depth-CNN for 2 epochs. Set the checkpoint:
#   vo-train --config training/configs/hybrid.yaml model.init_checkpoint=runs/posecnn/checkpoints/step_XXXXXXXX.pt
data:
  source: kitti_raw               # KITTI raw with the Eigen split (paper section 5); or synthetic / kitti_odometry / cityscapes / prepared
  root: ""                        # the KITTI raw root (DATE/DATE_drive_XXXX_sync); set with data.root=/path/to/kitti_raw
  eigen_test_split: ""            # the Eigen test list; its drives are excluded (e.g. ../shared/data/splits/eigen_test_files.txt)
  cameras: [2, 3]                 # both colour cameras, each a monocular clip (56 clips from 28 drives)
  height: 128                     # training size 128 x 416 (paper section 5)
  width: 416
  min_flow_px: 1.0                # static frames removed: mean Farneback flow under 1 pixel
  flip: true                      # horizontal-flip augmentation (cx adjusted)
model:
  pose: hybrid                    # Pose-CNN initialises DDVO
  init_checkpoint: ""             # REQUIRED: a posecnn checkpoint (Depth-CNN and Pose-CNN weights)
  freeze_pose_net: true           # the Pose-CNN is not trained
  width: 1.0                      # must match the checkpoint's Depth-CNN
  ddvo:
    levels: 1                     # the finest scale only: the Pose-CNN already gives a rough pose
    iterations: 10                # Gauss-Newton iterations
loss:
  normalize: true                 # inverse-depth normalisation (eq. 7), as in the posecnn run
  smoothness_weight: 0.01         # lambda (paper section 5)
optim:
  lr: 1.0e-4                      # Adam, paper section 5
  betas: [0.9, 0.999]
schedule:
  batch_size: 1                   # paper: 1
  epochs: 2                       # fine-tuning for 2 epochs
  checkpoint_every: 5000          # steps between checkpoints
