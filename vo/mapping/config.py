"""Settings of the local photometric bundle adjustment (``ba`` in ``vo/configs/default.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass

from vo.errors import ConfigError


@dataclass(frozen=True)
class BAConfig:
    """Settings of :class:`vo.mapping.LocalMapper`.

    Attributes:
        enabled: run the bundle adjustment at every new keyframe (False: the tracker takes each
            keyframe's depth as given, the front end alone). On by default: on twelve unseen
            600-frame worlds it lowers the shipped model's t_err on ten and the ATE on eleven
            (docs/mapping.md, "Holding pitch and roll"), and the long drives' t_err on all
            eleven.
        window: keyframes in the window (the oldest one is held fixed: it sets the gauge).
        points: active points in the whole window; each keyframe hosts ``points / window``, one
            per 16x16 cell first and the strongest of finer cells for the rest
            (:func:`vo.mapping.points.select_points`).
        prior_weight: weight of a relative-unit depth source's (a network's) inverse depth as a
            prior on each point, per unit of relative inverse-depth error squared, in the
            photometric residuals' units (intensity^2): 1e3 means a 3 % depth error costs as much
            as a 1.4 intensity-level residual. The images decide where they can; the prior
            holds the rest. 1e4 (ten times stiffer) held the network's wrong shapes in sharp turns,
            where they turn the camera: 1e3 lowered r_err on all eleven long drives (x0.76) and on
            29 of 32 unseen 600-frame worlds (docs/mapping.md).
        prior_weight_metric: the same for metric depth (ground truth, stereo), which is
            usually better than what a few keyframes triangulate: with 1e3 instead, exact depth
            gave 3x the ATE of the front end alone on a synthetic world, with 1e6 0.7x.
        scale_weight: with free prior scales, the weight of ``(s_k - s_k-1)^2`` between
            consecutive keyframes (intensity^2 per unit^2): 1e6 makes a 1 % jump cost 100,
            about a few residuals at the Huber threshold, so the network's frame-to-frame drift
            is followed where the images say so, and a keyframe whose points nothing else sees
            yet keeps its predecessor's scale.
        unit_weight: with free prior scales, the weight of ``(s_k - 1)^2`` on every keyframe's
            scale but the anchor's (intensity^2 per unit^2): the depth source's own unit. Without
            it the window's scale is carried only by the anchor, which each leaving keyframe
            hands on at its last estimate, so it can wander; 0 adds none.
        iterations: Levenberg-Marquardt iterations per new keyframe.
        huber_delta: Huber threshold of a photometric residual, intensity levels (DSO: 9).
        gradient_c: DSO's gradient weight ``c^2 / (c^2 + |grad I|^2)`` (intensity levels per
            pixel): high-gradient pixels are more sensitive to sub-pixel error.
        outlier_energy: a point whose mean squared residual per pixel of its pattern exceeds
            this (after the solve) is dropped: an occlusion or a moving object.
        min_scale: a point is compared in another keyframe only where its pattern appears at
            least this fraction of its size in the host (``z_host / z_target``): looking back
            along a forward drive the older keyframe has less detail there, and the residual is
            biased rather than noisy (measured on a synthetic world with exact depth and poses:
            median residual 3-6 levels forwards, 7-24 backwards).
        min_gradient: pixels with a smaller gradient magnitude are not selected as points.
        block: point selection keeps the strongest pixel of each ``block`` x ``block`` cell
            (several passes with halved thresholds until the keyframe's share is met).
        prior_scale: ``free``: each keyframe's depth prior gets a scale of its own (a network's
            unit drifts from frame to frame; the overlap between keyframes ties the scales, the
            fixed oldest keyframe sets it); ``fixed``: every prior at scale 1; ``auto``: free for
            relative-unit depth, fixed for metric depth (ground truth, stereo). Default ``fixed``:
            free scales drifted (a synthetic world with the shipped model: ATE 0.33 m without
            bundle adjustment, 1.06 m with free scales, 0.28 m with fixed ones).
        refine_depth: rebuild each new keyframe's dense depth for the front end from the window's
            refined points (a smooth per-region correction of the source's depth); relative-unit
            depth only: metric depth is kept as it is (correcting exact depth with points that
            carry the poses' errors gave 1.77x the front end's ATE on a synthetic world).
        refine_unit: with fixed prior scales, whether that correction may also change the
            keyframe's unit (the median of its points' log ratios) and not only its shape. Off,
            the trajectory's unit stays the depth source's, as fixed scales intend; on, the window's
            unit goes back to the front end, which tracks at it, and the next keyframe enters the
            window at it: a loop that lets the unit wander with the window's photometric noise
            (with the shipped model, held-out worlds 01-09: ATE x0.83 without it, lower on all
            nine; docs/mapping.md). Free prior scales always pass the unit on (it is theirs).
        graph_information_scale: with relative-unit depth (a network), the factor on the
            information of the relative pose (oldest keyframe of the window to the newest) handed
            to the pose graph, on top of its share ``1 / (keyframes - 1)`` (consecutive windows
            share their observations); 0 adds none. 10: the front end's edges, which take the
            network's depth as given, carry its heading errors into the graph, while the window's
            information leaves the depth free; at 1 the graph's heading was worse than the
            tracked trajectory's (docs/mapping.md, "The window's relative poses outweigh the
            front end's edges").
        graph_information_scale_metric: the same for metric depth (ground truth, stereo), whose
            front-end edges are not bent by the depth (10 instead: up to x1.29 of 1's ATE with
            exact depth on held-out worlds).
        marginalize: keep what a keyframe leaving the window says about the others as a
            quadratic prior (:mod:`vo.mapping.marginal`); off: drop it.
        depth_check: search each new keyframe's points along their epipolar lines in the
            previous keyframe (:mod:`vo.mapping.depth_check`); a point whose image clearly
            contradicts its prior starts at the depth found, its prior weight times
            ``depth_check_weight``. Relative-unit depth only (metric depth is trusted).
        depth_check_range: the search spans the prior's inverse depth divided and multiplied by this.
        depth_check_weight: factor on a contradicted point's prior weight (0 < w <= 1).
    """

    enabled: bool = True
    window: int = 7
    points: int = 1500
    prior_weight: float = 1e3
    prior_weight_metric: float = 1e6
    scale_weight: float = 1e6
    unit_weight: float = 0.0
    iterations: int = 6
    huber_delta: float = 9.0
    gradient_c: float = 50.0
    outlier_energy: float = 144.0
    min_scale: float = 0.8
    min_gradient: float = 6.0
    block: int = 16
    prior_scale: str = "fixed"
    refine_depth: bool = True
    refine_unit: bool = False
    graph_information_scale: float = 10.0
    graph_information_scale_metric: float = 1.0
    marginalize: bool = False
    depth_check: bool = False
    depth_check_range: float = 2.0
    depth_check_weight: float = 0.01

    def __post_init__(self) -> None:
        if self.window < 2:
            raise ConfigError(f"ba.window must be at least 2 keyframes, got {self.window}")
        if self.points < self.window:
            raise ConfigError(f"ba.points must be at least ba.window ({self.window}), got {self.points}")
        if not (self.prior_weight > 0 and self.prior_weight_metric > 0):
            raise ConfigError(f"ba.prior_weight and ba.prior_weight_metric must be positive, got "
                              f"{self.prior_weight}, {self.prior_weight_metric}")
        if not self.unit_weight >= 0:
            raise ConfigError(f"ba.unit_weight must be 0 or positive, got {self.unit_weight}")
        if not (self.graph_information_scale >= 0 and self.graph_information_scale_metric >= 0):
            raise ConfigError("ba.graph_information_scale and ba.graph_information_scale_metric must be 0 or positive "
                              f"(a negative information is no measurement), got {self.graph_information_scale}, "
                              f"{self.graph_information_scale_metric}")
        if self.iterations < 1:
            raise ConfigError(f"ba.iterations must be at least 1, got {self.iterations}")
        if self.prior_scale not in ("auto", "free", "fixed"):
            raise ConfigError(f"ba.prior_scale must be auto, free or fixed, got {self.prior_scale!r}")
        if self.depth_check_range <= 1.0:
            raise ConfigError(f"ba.depth_check_range must be above 1, got {self.depth_check_range}")
        if not 0.0 < self.depth_check_weight <= 1.0:
            raise ConfigError(f"ba.depth_check_weight must be in (0, 1], got {self.depth_check_weight}")
        if self.block < 4:
            raise ConfigError(f"ba.block must be at least 4 pixels, got {self.block}")
