# "Ours (DDVO)", paper section 5.1: DDVO from the identity pose, 5 pyramid levels coarse to
# fine, Depth-CNN trained from scratch (nothing to learn in the pose module).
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
  pose: ddvo                      # differentiable DVO instead of the Pose-CNN
  width: 1.0                      # Depth-CNN width (paper: the full network)
  ddvo:
    levels: 5                     # coarse to fine over 5 scales, to handle large motion from the identity
    iterations: 10                # Gauss-Newton iterations per level (the official code: at most 10)
    differentiable: true          # false: the pose is detached before the loss (the supplement's non-differentiable "DVO")
loss:
  normalize: true                 # inverse-depth normalisation (eq. 7)
  smoothness_weight: 0.01         # lambda (paper section 5)
optim:
  lr: 1.0e-4                      # Adam, paper section 5
  betas: [0.9, 0.999]
schedule:
  batch_size: 1                   # paper: 1 (larger batches work here)
  epochs: 10                      # results at the 10th epoch
  checkpoint_every: 5000          # steps between checkpoints
