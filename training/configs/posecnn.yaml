# "Ours (Pose-CNN)", paper section 5.1: Pose-CNN with inverse-depth normalisation (eq. 7).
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
  pose: posecnn                   # poses from the Pose-CNN, trained jointly
  width: 1.0                      # Depth-CNN width (paper: the full network)
loss:
  normalize: true                 # eta(d) = N d / sum(d) per image (paper eq. 7)
  normalization: image            # per image as the paper says (the official code: "triplet")
  smoothness_weight: 0.01         # lambda (paper section 5)
optim:
  lr: 1.0e-4                      # Adam, paper section 5
  betas: [0.9, 0.999]
schedule:
  batch_size: 1                   # paper: 1 (larger batches work)
  epochs: 10                      # results at the 10th epoch (the hybrid starts from this run)
  checkpoint_every: 5000          # steps between checkpoints
