# Defaults of vo-run (vo/run_config.py RunConfig). Override with --config FILE (a YAML file with
# any subset of these keys) and key=value arguments, e.g. graph.enabled=false tracking.dvo.levels=4.
# Unknown keys are refused. Command-line options (--depth, --rerun, --max-frames, --camera-height,
# --threads) set the matching keys and win over both.

width: 416  # working width in pixels for DVO (frames are resized, intrinsics follow).
height: 128  # working height; with ``keep_aspect`` it is derived from the source's aspect instead.
keep_aspect: true  # derive the height from the width and the source's aspect ratio, rounded to a multiple of ``size_multiple``.
size_multiple: 16  # the working height is a multiple of this (keeps the DVO pyramid exact).
threads: 0  # CPU threads for OpenCV and onnxruntime; 0 lets each library choose.
max_frames: 0  # process at most this many frames; 0 means all.
max_dropped_frames: 10  # unreadable frames (a truncated or corrupt image) in a row after which the run stops and writes what it tracked; fewer are skipped with a warning, flagged as dropped and given the motion model's pose.
depth:  # the depth source.
  source: auto  # ``auto`` (``gt`` on synthetic sequences, ``model`` elsewhere), ``model``, ``gt``, ``stereo`` or a path to an ``.onnx`` file; the ``--depth`` option sets it.
  native_resolution: false  # run the depth source on the source's full-size frame (then resize the depth to the working size) instead of on the working-size frame.
  stereo:  # SGBM settings for ``stereo``.
    max_disparity_fraction: 0.1  # disparity search range as a fraction of the image width (rounded up to a multiple of 16); 0.1 reaches about 2.7 m at KITTI's 0.54 m baseline.
    block_size: 0  # matching window (odd); 0 picks ``max(3, width / 250)`` rounded to odd.
    uniqueness_ratio: 10  # percent by which the best match must beat the second best.
    lr_max_diff: 1  # largest left-right disparity disagreement in pixels; pixels beyond it are invalid.
    speckle_window: 100  # largest blob (pixels) of disparity outliers removed; 0 disables the filter.
    speckle_range: 2  # disparity variation (pixels) allowed inside a connected blob.
    min_disparity_px: 1.0  # disparities below this (far points, unreliable depth) are invalid.
  prefetch: true  # read the next frame and predict its depth in a worker thread while the current one is tracked (same results, one frame read ahead; ``timings_s`` then gives the worker's read and depth seconds and, as ``wait``, the time the loop waited for it).
  mirror_confidence: false  # a network also predicts the left-right mirrored image (one batch of two) and gives, per pixel, how far the two predictions disagree (|log d - log d_mirrored|, 5x5 median) as its relative depth error, which DVO adds in quadrature to ``tracking.dvo.depth_relative_error``: a wall filling the view, which the network gets wrong, is where it disagrees with itself. Measured (docs/mapping.md): long drive 07 t_err 4.12 -> 2.27 %, seventeen unseen 600-frame worlds x0.96, elsewhere within the noise, at up to a quarter of the frame rate; so off by default. No effect on gt or stereo.
tracking:  # keyframes, motion model, scale (``vo.tracking.TrackingConfig``).
  dvo:  # solver settings.
    levels: 5  # pyramid levels (5 at 416x128 goes down to 26x8); fewer are used if the image is too small for them (a level needs at least ``min_level_size`` pixels per side).
    max_iterations: 30  # Gauss-Newton iterations per level (at most).
    convergence: 1e-05  # the finest level stops when the update is below this, measured as ``max(|omega|, |v| * mean inverse depth)`` (radians; ``|v| / depth`` is the parallax angle the translation step causes, so the test is independent of the depth unit). Level ``l`` uses ``convergence * 2^l``: the same fraction of its (2^l times wider) pixel, since the finer levels refine what it leaves.
    huber_delta: 10.0  # Huber threshold on the residual in intensity units (0..255); <= 0 means plain least squares.
    min_in_view: 0.3  # the fraction of the used reference pixels that must land inside the current image (at the finest level) for a successful result; coarser levels below it are skipped.
    pixel_fraction: 0.5  # fraction of the valid reference pixels used per level, those with the largest gradient magnitude (1.0 = every valid pixel with a non-zero gradient).
    min_pixels: 50  # a level with fewer usable pixels is skipped; if the finest level has fewer, the result is a failure.
    min_level_size: 8  # smallest image side (pixels) of a pyramid level.
    max_condition: 10000000000.0  # a weighted Hessian with a larger condition number is treated as singular.
    max_photometric_error: 35.0  # a final mean absolute residual above this (intensity units) is a failure: aligned natural images stay well below it, misaligned ones reach 40-60.
    max_extrapolation: 3.0  # largest stretch of a Gauss-Newton step that continues the previous one (steps shrinking geometrically, as when the inverse-compositional Hessian of the reference overestimates the current image's curvature, are summed as a series ``xi / (1 - rho)``); 1 = plain Gauss-Newton steps. An overshoot raises the cost and is undone.
    max_depth_gradient: 0.05  # reference pixels where log depth changes by more than this per pixel (times 2^l at pyramid level l) are not used; 0 uses them all. Depth edges have the largest image gradients (so DVO picks them) and the least reliable depth (a predicted or resized map blends both sides). Unit-free; a plane stays in (the road's log depth changes by 1/(v - cy) per row). Measured on synthetic worlds 01, 02, 03, 07 with ground-truth depth: ATE after Sim(3) 1.8-5.5x lower, snippet ATE 2.4-3.4x lower; neutral on the real KITTI 06 clip with stereo depth.
    depth_relative_error: 0.3  # how far off the reference depth may be (relative error of inverse depth, one standard deviation); ground-truth depth (--depth gt) is taken as exact. A pixel whose inverse depth is off by this fraction moves its warp by that fraction of its translation flow, an intensity error of about e |J_t . t| (t: the initial guess's translation); added in quadrature to depth_noise_scale it divides the pixel's weight by 1 + (e |J_t . t| / depth_noise_scale)^2, so the pixels whose warp the depth decides (near, gradient along the epipolar line) count less and a structured depth error bends the pose less. 0 = depth taken as exact (the paper's DVO). Chosen on the tuning worlds 10-13 (0.1 / 0.3 / 1.0: ATE x1.00 / x0.94 / x0.98, snippet x0.82 / x0.80 / x0.83 against 0); measured on unseen worlds in docs/mapping.md.
    depth_noise_scale: 10.0  # the photometric noise (intensity units) the depth's intensity error is weighed against; only depth_relative_error / depth_noise_scale matters.
    recheck_guess: true  # a pyramid level after the first one solved starts from whichever of the coarser levels' pose and the initial guess (the motion model's) its cost prefers, when the coarser levels moved the guess by more than one pixel of the coarsest level. The 26x8 and 52x16 levels can prefer a wrong minimum (a sideways slide for a forward motion in a sharp turn, a car driving along filling much of them) and the finer levels then stay in its basin. Measured on 18 unseen 600-frame worlds (24-41): ground-truth depth ATE x0.37, the model x0.93 (snippet x0.87); the real KITTI 06 clip with the model 0.73 -> 0.45 m; neutral on the tuning worlds 10-13 (docs/mapping.md). false: every level goes on from the coarser one (the paper's coarse to fine).
  keyframe_min_in_view: 0.7  # new keyframe when the in-view fraction against the keyframe drops below this.
  keyframe_translation: 0.1  # new keyframe when the translation from the keyframe exceeds this fraction of the keyframe's median depth.
  keyframe_rotation_deg: 5.0  # new keyframe when the rotation from the keyframe exceeds this.
  extra_keyframes: 1  # how many older keyframes each frame is also tracked against; each success is one more graph measurement (redundancy for smoothing). Costs one DVO solve per frame and older keyframe.
  extra_finest_level: 0  # the pyramid level those extra solves stop at (0 = full size). They start from the pose just tracked, composed with the keyframe poses, so their coarse levels converge at once. A coarser stop is cheaper (level 1: about a quarter of the full-size cost) but measurably less precise: on synthetic sequences level-1 extra edges made smoothing worse than none on some sequences.
  retry_at_rest: true  # when DVO fails from the constant-velocity guess, solve again from the previous frame's pose and from the keyframe's and keep the successful solve with the lowest photometric error: after one wrongly tracked frame the guess repeats its wrong velocity and every later frame starts outside DVO's basin (a fast turn on an unseen world: 8 frames lost in a row). Costs solves only on a failure (and on a suspect success, below).
  retry_error_ratio: 1.5  # with retry_at_rest, a success whose photometric error exceeds this many times the previous tracked frame's is retried the same way and the lowest-error solve kept (DSO's re-track threshold, setting_reTrackThreshold 1.5): in a sharp turn DVO can converge from a wrong velocity to a wrong minimum that still passes max_photometric_error. null: failures only.
  lost_after: 2  # consecutive DVO failures after which the current frame becomes a keyframe at its motion-model pose.
  motion_information: 0.01  # information of the motion-model measurement that links a failed frame to the previous one in the graph, as a fraction of the last successful DVO measurement's: weak, it only keeps the graph determined; relative, so it is in the measurements' units whatever the depth's unit.
  keyframe_scale: source  # how a new keyframe's depth gets the trajectory's unit (without camera_height): ``source`` uses it as the depth source gives it (metric depth; a learned model with a consistent output scale, as ours: the scale anchor holds each image's mean raw inverse depth); ``align`` rescales it to agree with the previous keyframe's geometry, for sources whose scale changes from frame to frame (with predicted depth each alignment inherits the depth's distance-dependent errors and the scale drifts: measured ATE 2-13x that of ``source`` with the default model on held-out synthetic worlds 01-04).
  unit_outlier_ratio: 1.5  # with keyframe_scale source, no camera_height and a network's depth: a frame due to become a keyframe whose depth, aligned to the current keyframe's geometry, needs a factor further than this from the source's unit (either way) is one where the network got the whole image wrong (a wall filling the view: 1.7-6x on unseen synthetic worlds, against a keyframe-to-keyframe spread of 1-4 % and at most 1.25x otherwise). While it still sees half of keyframe_min_in_view of the keyframe it does not become one (the next frame is tried); below that it becomes one at the alignment's factor, and the next keyframe starts from the source's unit again. Not checked against the first keyframe, nor against one made at a pose DVO did not track. null: no check.
  unit_outlier_frames: 10  # at most this many such frames in a row stay off a keyframe; for as many more each due frame becomes one at the alignment's factor; after twice this many the next due frame becomes one at the source's unit (a disagreement that outlasts the network's failures, measured at 1-11 frames, is its unit having moved with the scene: a 5x swing over the first 80 frames of long drive 08).
  camera_height: null  # camera height above the ground in metres; when set, every keyframe's depth is scaled to metres with the ground plane (falling back to ``keyframe_scale`` where no plane is found).
  road_attitude_sigma_deg: 5.0  # standard deviation (degrees) of a per-keyframe measurement, in the pose graph, that the road's normal (the ground plane fitted in the keyframe's depth) points the same way in the world as at the first keyframe: a camera on a car keeps its tilt to the road, and roads tilt by a few degrees (grades up to 6-10 %: 3.4-5.7 deg). It holds the pitch and roll that the front end drifts in (with the model, 29 deg of pitch over a 3.7 km drive). Relative-unit depth (a network) only: with metric depth (ground truth, stereo) the front end holds its tilt better than roads keep theirs (synthetic worlds 01-09 with exact depth: ATE x1.32 with it). null: none (a handheld camera, no road in view).
  scale_min_pixels: 100  # fewest co-visible pixels for a keyframe scale alignment; with fewer the previous keyframe's factor is reused.
  map_stride: 8  # pixel subsampling of the keyframe points kept for the map / viewer.
  map_keyframes: 30  # how many of the most recent keyframes keep their points in camera coordinates (placed with the final poses at the end); older keyframes' points are placed with the graph's estimate at that moment and go into the capped map (``map.max_points``), so memory stays bounded on long sequences.
graph:  # pose-graph smoothing (``vo.graph.GraphConfig``).
  enabled: true  # False turns the graph into a pass-through (estimates = initial guesses).
  robust_kernel: huber  # "huber", "cauchy" or "none" (plain Gaussian).
  robust_threshold: 1.345  # kernel parameter on the whitened error (units of sigma).
  information_scale: 0.001  # factor on every measurement's information. DVO treats pixels as independent, which makes its information far too confident in absolute terms; the factor brings whitened errors of good measurements to O(1), so that the robust threshold means what it says. Only the ratio between measurements matters otherwise.
  prior_sigma: 1e-06  # standard deviation (rad and pose units) of the prior on the first pose.
  window: 100  # updates (frames) a node stays in the online fixed-lag smoother after the last measurement that uses it; older nodes are marginalised so each online step costs the same however long the sequence. The final batch solve uses every factor regardless.
  relinearize_threshold: 0.01  # iSAM2 relinearisation settings.
  relinearize_skip: 1  # iSAM2 relinearisation settings.
  batch_max_iterations: 100  # Levenberg-Marquardt iterations of the final :meth:`PoseGraph.optimize`.
  min_eigen_ratio: 1e-06  # smallest eigenvalue of a measurement's information relative to its largest, after scaling rotation and translation to unit mean information each: caps each factor's condition number whatever the depth's unit, so a solve that saw only road or sky cannot make the online system singular.
ba:  # the local photometric bundle adjustment over the keyframe window (``vo.mapping.BAConfig``; docs/mapping.md).
  enabled: true  # run it at every new keyframe: refined keyframe poses and depth go to the front end and a relative pose to the graph (false: the front end alone). On twelve unseen 600-frame worlds it lowers the shipped model's t_err on ten and the ATE on eleven, and the long drives' t_err on all eleven (docs/mapping.md).
  window: 7  # keyframes in the window; the oldest is held fixed (gauge and scale).
  points: 1500  # active points in the whole window (each keyframe hosts points / window: the strongest pixel of each 16x16 cell first, then the strongest of finer cells for the rest).
  prior_weight: 1000.0  # weight of a network's inverse depth as a prior on each point, per unit of relative inverse-depth error squared, in intensity^2 (1e3: a 3 % error costs like a 1.4-level residual; 1e4 held the network's wrong shapes in sharp turns, where they turn the camera: docs/mapping.md).
  prior_weight_metric: 1000000.0  # the same for metric depth (ground truth, stereo), usually better than a few keyframes triangulate (1e3 gave 3x the front end's ATE with exact depth on a synthetic world, 1e6 0.7x).
  scale_weight: 1000000.0  # with prior_scale free: weight of (s_k - s_k-1)^2 between consecutive keyframes' prior scales (intensity^2 per unit^2).
  unit_weight: 0.0  # with prior_scale free: weight of (s_k - 1)^2 on every keyframe's prior scale but the anchor's, the depth source's own unit (0: none; free scales with 1e5 measured no better than fixed ones on held-out worlds, docs/mapping.md).
  iterations: 6  # Levenberg-Marquardt iterations per new keyframe.
  huber_delta: 9.0  # Huber threshold of a photometric residual, intensity levels (DSO's).
  gradient_c: 50.0  # DSO's gradient weight c^2 / (c^2 + |grad I|^2), intensity levels per pixel.
  outlier_energy: 144.0  # a point whose gradient-weighted mean squared residual per pattern pixel exceeds this after the solve is dropped (occlusion, moving object).
  min_scale: 0.8  # a point is compared in another keyframe only where its pattern appears at least this fraction of its host size (looking back along a forward drive the older keyframe has less detail: median residual 7-24 levels against 3-6 forwards, biased, not noisy).
  min_gradient: 6.0  # a point's gradient must beat its cell's median by this (intensity levels per pixel).
  block: 16  # point selection takes the strongest pixel per block x block cell, then halves the cell until the keyframe's share is met.
  prior_scale: fixed  # fixed (every prior at scale 1), free (each keyframe's prior gets its own scale, tied by the overlap and scale_weight) or auto (free for relative-unit depth); free drifted on a synthetic world with the shipped model (ATE 1.06 m against 0.28 m fixed, 0.33 m without bundle adjustment).
  refine_depth: true  # rebuild each new keyframe's dense depth for the front end from the window's refined points projected into it (their depth ratios spread by normalised convolution); relative-unit depth only (correcting exact depth this way gave 1.77x the front end's ATE on a synthetic world).
  refine_unit: false  # with fixed prior scales, whether that correction may change the keyframe's unit (the median of its points' log ratios) as well as its shape; false keeps the depth source's unit. Passing the window's unit on closes a loop through the front end that lets the unit wander (with the shipped model, held-out worlds 01-09: ATE x0.83 without it, lower on all nine; docs/mapping.md). Free prior scales always pass it on.
  graph_information_scale: 10.0  # relative-unit depth (a network): factor on the information of the oldest-to-newest relative pose handed to the pose graph, on top of its share 1 / (keyframes - 1) (consecutive windows share their observations); 0 adds none. The front end's edges take the network's depth as given and carry its heading errors into the graph; the window leaves the depth free. 10 against 1: on the ten 600-frame worlds 24-33 it was chosen on, r_err x0.70 (all ten), t_err x0.95; on the long drives, not used to choose it, r_err x0.76 (docs/mapping.md).
  graph_information_scale_metric: 1.0  # the same for metric depth (ground truth, stereo), whose front-end edges the depth does not bend (10: up to x1.29 of 1's ATE with exact depth on held-out worlds).
  marginalize: false  # keep what a keyframe leaving the window says about the others as a Schur-complement prior (DSO's marginalisation, no first-estimate Jacobians); false drops it (docs/mapping.md measures both).
  depth_check: false  # search each new keyframe's points along their epipolar lines in the previous keyframe; a point the image clearly contradicts starts at the depth found, its prior weakened (vo/mapping/depth_check.py; relative-unit depth only).
  depth_check_range: 2.0  # the search spans the prior's inverse depth divided and multiplied by this.
  depth_check_weight: 0.01  # factor on a contradicted point's prior weight.
rerun:  # the Rerun view.
  mode: "off"  # ``off``, ``save`` (write an .rrd, headless) or ``live`` (spawn or connect to a viewer).
  path: ""  # the .rrd file for ``save``; empty means ``OUT/NN.rrd``.
  url: ""  # for ``live``, a viewer's gRPC URL to connect to; empty spawns a new viewer.
  memory_limit: 25%  # the spawned viewer's memory limit (``"2GB"``, ``"25%"``).
  jpeg_quality: 80  # 1..100, quality of the logged images.
  depth_every: 1  # log the depth image every this many frames.
  trajectory_every: 5  # re-log the estimated trajectory every this many frames.
  map_every: 10  # log the keyframe map every this many keyframes.
map:  # the keyframe point map.
  enabled: true  # collect keyframe points and write ``map.ply``.
  voxel_size: 0.0  # voxel edge for downsampling in world units; 0 picks 1% of the first frame's median depth (so relative-scale depth works too). Points per keyframe are set by ``tracking.map_stride``.
  max_points: 200000  # cap of the map; when passed, the voxel size doubles and the map is re-downsampled.
