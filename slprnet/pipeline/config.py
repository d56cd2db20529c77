"""Every threshold of the inference pipeline: :class:`PostprocessConfig` and its :class:`IcpConfig`, each
with the reason for its default next to it.

Sizes are expressed as factors of the object's diameter (smallest bounding sphere) so that one
configuration serves a 3 cm screw and a 30 cm housing.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class IcpConfig:
    """Thresholds of the ICP refinement (:mod:`slprnet.pipeline.refine`). Lengths are x diameter.

    Attributes:
        method: ``"generalized"`` (Open3D generalized ICP, plane-to-plane; the default) or
            ``"point_to_plane"`` (Open3D point-to-plane with a Tukey kernel, a stage redone point-to-point
            where it blows up). :mod:`slprnet.pipeline.refine` says why generalized is the default.
        model_points: surface points sampled once per object (enough to constrain a pose, few enough
            that one ICP stays in the tens of milliseconds).
        distance_factors: max correspondence distance per coarse-to-fine stage; (0.2, 0.1, 0.05) is
            2 / 1 / 0.5 cm for a 10 cm part: the first stage reaches the network's translation error, the
            last one the depth noise.
        min_distance_m: floor of those distances, about the depth noise of a bin-picking sensor.
        max_iterations: ICP iterations per stage.
        convergence_tolerance: a stage stops early once an iteration changes its fitness by less than
            this and its inlier RMSE by less than this many metres (Open3D's ``relative_fitness`` and
            ``relative_rmse``, absolute differences despite their names; 1e-6 is Open3D's default). Below
            one inlier's share of the fitness (1 / the visible samples, ~1e-3), it means: no inlier gained
            or lost, and the RMSE moved by less than the tolerance. 1e-5 (10 µm) stops the stages that only
            creep on micrometre steps, which Open3D's default lets run to ``max_iterations``
            (``docs/tuning.md``).
        source_normals: give generalized ICP the model samples' own (mesh) normals; off, Open3D estimates
            each sample's normal from its 20 nearest samples, every stage. Off because the estimated
            normals gave the better poses at the same cost; only the network-pose path (no search) saves a
            little time with the mesh's (``docs/tuning.md``).
        crop_radius_factor: scene points within this radius of the instance centre are matched; 0.6 covers
            the whole object (radius 0.5) plus the network's translation error.
        target_voxel_factor: voxel size used to thin dense crops (full-resolution depth), 0 to disable;
            0.01 keeps ~1 mm detail for a 10 cm part.
        normal_radius_factor, normal_max_nn: neighbourhood of the scene normal estimation.
        facing_cos: a model point is camera-facing when ``n . (camera - p) / |camera - p| > facing_cos``
            (and it must not be hidden by the rest of the model either).
        min_crop_points: fewer scene points than this near the instance: no refinement.
        min_fitness: accept ICP only if at least this fraction of the visible model points found a scene
            point within the final correspondence distance (occluded parts legitimately lower it).
        max_translation_factor, max_rotation_deg: accept ICP only if it moved the pose less than this
            (symmetry-aware); larger moves mean it slid onto a neighbour or the bin.
        search_starts: start rotations of the multi-start pose search for an asymmetric object (fewer for
            symmetric ones, see :func:`slprnet.pipeline.search_starts.start_rotations`); the network's own
            rotation is always tried too. 0 refines the network's pose only.
        search_samples: model samples used by the search (every ``model_points // search_samples``-th).
        search_distance_factors, search_iterations: rounds of point-to-point ICP (correspondence distance
            per round, iterations per pose): all starts in the first round, survivors in the next. Open3D
            stops a converged ICP early, so a generous cap only spends time on poses still moving.
        search_convergence_tolerance: the same early stop for the search's point-to-point ICP. Why it
            stays at Open3D's 1e-6: point-to-point ICP creeps towards the basin, and stopping it sooner
            leaves poses short of it (``docs/tuning.md``).
        search_survivors: poses that go on to the next round after each round but the last (one entry
            fewer than ``search_distance_factors``; the last round keeps ``search_keep``).
        search_crop_factor: scene points within this radius of the network's centre are searched (0.8:
            the part's radius 0.5 plus the network's translation error).
        search_voxel_factor: voxel size the searched scene points are thinned to.
        search_keep: best search results refined coarse-to-fine; the best after refinement is returned.
            One: the search's own ranking, made on poses its last round already fitted, rarely puts the
            better pose second, and each refined candidate is the costliest step of a part's search
            (``docs/tuning.md``).
        search_refine_factors: the coarse-to-fine stages (as ``distance_factors``) that refine the search's
            results. Without ``distance_factors``' first, coarse stage: that one exists to reach the network's
            translation error, and the search's rounds have already closed it (``docs/tuning.md``).
        search_offset_factor, search_offset_starts: the search also starts ``search_offset_starts``
            rotations (asymmetric count, fewer for symmetric objects as for ``search_starts``) from each of
            six centres shifted by this factor along and across the camera ray
            (:func:`slprnet.pipeline.search_starts.offset_centres`); all starts compete in the same rounds.
            0 turns it off. Why it exists: many misses are poses the depth test prefers but the search
            never reached, brackets and bricks flipped around a network centre a fraction of a diameter
            off (``benchmarks/model/search_misses.py``). Why it is off: more starts also give the depth
            test more wrong poses to prefer, and it cost about twice the time for no gain
            (``docs/tuning.md``).
        search_self_occlusion: the search's ICP source and depth test use the model samples the camera
            sees under each pose (:meth:`~slprnet.pipeline.model_surface.ModelSurface.visible`: facing it
            and not hidden by the model itself, a ray cast against the mesh), as the refinement's final depth
            test does; off, only the camera-facing ones (by their normals). Why: for a non-convex part (the
            bracket's inner faces, the bunny's ears) a facing sample hidden by the part itself reads as
            missing evidence, so the search ranked the true pose below wrong ones that the final test
            prefers (``docs/tuning.md``).
        refine_score_ratio: of those, only the ones whose search score reaches this fraction of the best
            one's are refined (the refinement's generalized ICP is the costliest step of the pipeline; a
            candidate far behind after the search rarely overtakes). 0 refines all ``search_keep``: off
            by default, since the shipped figures were measured so (``docs/tuning.md``).
        depth_tolerance_factor: depth difference still counted as the same surface in the depth test
            (floored at ``min_distance_m``).
        violation_weight: weight of a model sample the camera sees through, against one that matches.
        track_distance_factors: the coarse-to-fine stages (as ``distance_factors``) that refine a pose
            carried over from an earlier frame (:attr:`EstimateOptions.priors`). Why the last stage only:
            a part that stayed is within a millimetre or two of its prior, and one that moved further is
            searched again anyway (its refined score falls below :attr:`PostprocessConfig.track_keep_ratio`
            of its searched score); the coarse stages only cost time (``benchmarks/model/tracking.py``).
        score_view_fraction: a searched instance's score, the share of its visible side the depth data
            confirms, is taken over at least this fraction of the object's typical visible side (the
            median over views, :meth:`~slprnet.pipeline.model_surface.ModelSurface.typical_visible`): a pose
            that shows the camera a sliver only (a gear edge-on, fitted into another part's face) cannot score
            high on a handful of confirmed samples (the UR5 demo picked such wrong edge-on gears). 0 turns
            it off; the ranking of correct poses hardly changes with it.
    """

    method: str = "generalized"
    model_points: int = 2000
    distance_factors: tuple[float, ...] = (0.2, 0.1, 0.05)
    min_distance_m: float = 0.002
    max_iterations: int = 30
    convergence_tolerance: float = 1e-5
    source_normals: bool = False
    crop_radius_factor: float = 0.6
    target_voxel_factor: float = 0.01
    normal_radius_factor: float = 0.1
    normal_max_nn: int = 30
    facing_cos: float = 0.0
    min_crop_points: int = 20
    min_fitness: float = 0.3
    max_translation_factor: float = 0.25
    max_rotation_deg: float = 30.0
    search_starts: int = 72
    search_samples: int = 400
    search_distance_factors: tuple[float, ...] = (0.25, 0.1)
    search_survivors: tuple[int, ...] = (12,)
    search_iterations: int = 100
    search_convergence_tolerance: float = 1e-6
    search_crop_factor: float = 0.8
    search_voxel_factor: float = 0.02
    search_keep: int = 1
    search_refine_factors: tuple[float, ...] = (0.1, 0.05)
    search_offset_factor: float = 0.0
    search_offset_starts: int = 24
    search_self_occlusion: bool = True
    refine_score_ratio: float = 0.0
    depth_tolerance_factor: float = 0.02
    violation_weight: float = 2.0
    score_view_fraction: float = 0.5
    track_distance_factors: tuple[float, ...] = (0.05,)

    def __post_init__(self) -> None:
        if not 0.0 <= self.score_view_fraction <= 1.0:
            raise ValueError(f"score_view_fraction must lie in [0, 1], got {self.score_view_fraction}")
        if self.method not in ("generalized", "point_to_plane"):
            raise ValueError(f"method must be 'generalized' or 'point_to_plane', got {self.method!r}")
        for name in ("distance_factors", "search_refine_factors", "track_distance_factors"):
            factors = getattr(self, name)
            if not factors or any(f <= 0 for f in factors):
                raise ValueError(f"{name} must be a non-empty tuple of positive factors, got {factors}")
        if self.model_points < 10:
            raise ValueError(f"model_points must be >= 10, got {self.model_points}")
        if self.search_starts < 0:
            raise ValueError(f"search_starts must be >= 0, got {self.search_starts}")
        if not (0.0 <= self.convergence_tolerance < 1.0 and 0.0 <= self.search_convergence_tolerance < 1.0):
            raise ValueError(
                f"convergence_tolerance and search_convergence_tolerance must lie in [0, 1), got "
                f"{self.convergence_tolerance} and {self.search_convergence_tolerance}"
            )
        if not 10 <= self.search_samples <= self.model_points:
            raise ValueError(
                f"search_samples must be in [10, model_points={self.model_points}], got {self.search_samples}"
            )
        if len(self.search_survivors) != len(self.search_distance_factors) - 1:
            raise ValueError(
                f"search_survivors needs one entry fewer than search_distance_factors "
                f"{self.search_distance_factors}, got {self.search_survivors}"
            )
        if any(f <= 0 for f in self.search_distance_factors) or any(n < 1 for n in self.search_survivors):
            raise ValueError(
                f"search_distance_factors must be positive and search_survivors >= 1, got "
                f"{self.search_distance_factors} and {self.search_survivors}"
            )
        if self.search_keep < 1:
            raise ValueError(f"search_keep must be >= 1, got {self.search_keep}")
        if self.search_offset_factor < 0 or self.search_offset_starts < 0:
            raise ValueError(
                f"search_offset_factor and search_offset_starts must be >= 0, got "
                f"{self.search_offset_factor} and {self.search_offset_starts}"
            )
        if not 0.0 <= self.refine_score_ratio <= 1.0:
            raise ValueError(f"refine_score_ratio must lie in [0, 1], got {self.refine_score_ratio}")


@dataclass(frozen=True)
class PostprocessConfig:
    """Thresholds of post-processing (:mod:`slprnet.pipeline.postprocess`). Lengths are x diameter.

    Attributes:
        min_visibility: sampled points whose predicted visibility is below this are ignored; such points
            belong to barely visible instances whose votes are the least reliable (paper, Eq. 7).
        max_vote_offset_factor: a predicted centre farther than this from its own point is impossible
            (the centroid of a part lies within one diameter of each of its surface points) and is dropped.
        bandwidth_factor: mean-shift bandwidth; 0.25 keeps neighbouring parts apart while noisy votes of
            one part still meet (:mod:`slprnet.pipeline.postprocess`, ``docs/tuning.md``).
        min_support: fewest votes (sampled points) an instance needs.
        rotation_outlier_deg: members whose (symmetry-aware) rotation is farther than this from the
            cluster's medoid are left out of the rotation average.
        nms_radius_factor: of two instances whose centres are closer than this, only the higher-scored is
            kept (two parts cannot share a centre); applies across classes with the smaller diameter when
            ``nms_across_classes``.
        max_instances: at most this many instances per cloud, best score first.
        min_score: instances scoring below this are dropped.
        resample_seed: seed of the deterministic resampling to N points.
        passes: resamplings of each cloud the network sees (seeds ``resample_seed + i``), their votes
            clustered together; the network sees only N of the cloud's points and samples K of those, so a
            sparsely sampled part may get too few votes in one pass; three gave the best poses, more
            only cost time (``docs/tuning.md``).
        min_points: fewest points a cloud must keep after cleaning.
        alternative_class_prob: with the pose search on, an instance is also searched as every other
            class whose mean probability among the votes near its centre reaches this, and it keeps the
            class whose fit explains the most observed surface (the network confuses classes in mixed
            bins; a part searched with the wrong model is lost). 1 or more turns it off; a request's class
            filter limits it. It lifts mixed bins a lot and costs single-class bins a little and about
            twice the time, so a cell that knows its bin's part should pass it as the class filter
            (``docs/tuning.md``).
        alternative_skip_fraction: an instance's alternative classes are not searched when the search
            as its network class already confirms at least this share of the visible side of its best fit
            (the instance score's measure, over the search's samples); 0 searches them always. Off: the
            saving (a few per cent of a mixed bin at 0.8-0.9) is too small to change the shipped figures
            for; kept for integrators (``SLPRNET_POSE_ALTERNATIVE_SKIP_FRACTION``, ``docs/tuning.md``).
        max_alternative_classes: at most this many alternatives per instance, most probable first (each
            one more search per instance; fewer lose mixed-bin parts the network confused).
        alternative_choice: ``"searched"``: the class is chosen by the area the multi-start search's
            best fit explains, and only that class's candidates are refined; ``"refined"``: every class is
            refined and chosen by its refined fit (the refinement's generalized ICP is the costliest step
            of the pipeline, so that pays it once per class, and chooses better: ``docs/tuning.md``).
        alternative_refine_ratio: with ``"refined"``, only the classes whose search fit explains at least
            this fraction of the best class's explained area are refined (0 refines every class searched;
            a class whose search fit is far behind rarely wins after refinement, and each refinement is
            three generalized-ICP stages per candidate; fewer refined alternatives also switch fewer parts
            to a wrong class: ``docs/tuning.md``).
        track_radius_factor: a pose of an earlier frame (:attr:`EstimateOptions.priors`) is tried for a
            detected instance of its class (or of one of the instance's alternative classes) whose network
            centre lies within this radius of the network centre the pose was found for; nearest pairs
            first, each prior and each instance in one pair at most.
        track_keep_ratio: a prior refined onto the new frame is kept, and the instance not searched, when
            it scores at least this fraction of the score the search gave that part; below, the part
            moved, was picked or covered, and it is searched again.
        track_verify_ratio: a prior whose pose, unmoved, already scores at least this fraction of the
            score the search gave that part is kept as it is, without ICP (a part that has not moved; ICP
            would only move it by the new frame's noise, at several times the cost of the depth test); 0
            refines every prior. It saves most on a static bin; where picks move parts between frames it
            changes little (``benchmarks/model/tracking.py``, ``docs/tuning.md``).
        track_max_frames: a part carried over this many frames in a row is searched again, which bounds
            how long a pose can drift from what a new search would find.
        track_min_score, track_visibility_rise: a part whose search scored below ``track_min_score`` (a
            pose the search could not explain well: a buried part, or none) is searched again as soon as
            the network sees more of it than in the frame before (its mean predicted visibility rose by more
            than ``track_visibility_rise``): a part a pick uncovers is searched in the next frame, not only
            after ``track_max_frames``, while parts that stay buried are not searched frame after frame.
        hypotheses: with a rotation stage (:mod:`~slprnet.pipeline.rotation_stage`), the rotation modes
            per instance and class that the pose search starts from (the network's own rotation is one more).
        hypothesis_separation_deg: the least angle (symmetry-aware) between two of those modes.
        hypothesis_min_ratio: a mode less probable than this fraction of the most probable one is not
            searched (:func:`~slprnet.pipeline.rotation_stage.rotation_modes`): each mode is one more
            start of the part's search, and a view the stage is sure of needs few; 0 searches all
            ``hypotheses``.
        fallback_score: with a rotation stage, a part whose best pose from the hypotheses scores below
            this is searched again from ``icp.search_starts`` uniform starts, and keeps the better fit; 0
            never falls back (nor does ``icp.search_starts = 0``).
        fallback_visibility_ratio: with it above 0, the fallback's bar for a part is the lower of
            ``fallback_score`` and this times the part's predicted visibility (:attr:`Instance.visibility`):
            a correct pose of a half-buried part confirms about half of its visible side, so an absolute
            bar sends every buried part to the uniform search, which finds no better pose for it.
        grow_segments: without a segment stage (or for an instance it marks too few points of), an
            instance's segment also takes the samples of its class that no cluster claimed and that lie
            within its reach: the part's radius about its origin plus ``segment_margin_factor``
            (:func:`~slprnet.pipeline.rotation_stage.grow_members`). Off: the segment is its cluster's votes
            alone. Off by default: the grown segments cover more of a bracket but the rotation stage,
            trained on the clusters' segments, did no better on them (``docs/tuning.md``).
        segment_margin_factor: the margin of that reach, for the error of the instance's centre (the
            segment stage's reach has its own, in its metadata).
        segment_passes: times the segment stage cuts an instance's ball, each after the first around the
            centre the previous mask implies (:mod:`~slprnet.pipeline.segments`): the first stage's centre
            lies up to a quarter of a diameter off, and a ball around it misses the far end of an elongated
            part. Each pass is one more batch through the segment network, of the parts whose ball moved by
            more than 0.02 diameters.
        icp: :class:`IcpConfig`.
    """

    min_visibility: float = 0.1
    max_vote_offset_factor: float = 1.0
    bandwidth_factor: float = 0.25
    min_support: int = 5
    rotation_outlier_deg: float = 45.0
    nms_radius_factor: float = 0.3
    nms_across_classes: bool = True
    max_instances: int = 100
    min_score: float = 0.0
    resample_seed: int = 0
    passes: int = 3
    min_points: int = 32
    alternative_class_prob: float = 0.05
    max_alternative_classes: int = 4
    alternative_choice: str = "refined"
    alternative_refine_ratio: float = 0.5
    alternative_skip_fraction: float = 0.0
    track_radius_factor: float = 0.3
    track_keep_ratio: float = 0.9
    track_verify_ratio: float = 0.95
    track_max_frames: int = 10
    track_min_score: float = 0.5
    track_visibility_rise: float = 0.15
    hypotheses: int = 8
    hypothesis_separation_deg: float = 20.0
    hypothesis_min_ratio: float = 0.0
    fallback_score: float = 0.5
    fallback_visibility_ratio: float = 0.8
    grow_segments: bool = False
    segment_margin_factor: float = 0.1
    segment_passes: int = 3
    icp: IcpConfig = field(default_factory=IcpConfig)

    def __post_init__(self) -> None:
        if self.hypotheses < 1:
            raise ValueError(f"hypotheses must be >= 1, got {self.hypotheses}")
        if not 0.0 <= self.hypothesis_separation_deg < 180.0:
            raise ValueError(
                f"hypothesis_separation_deg must lie in [0, 180), got {self.hypothesis_separation_deg}"
            )
        if not 0.0 <= self.hypothesis_min_ratio <= 1.0:
            raise ValueError(f"hypothesis_min_ratio must lie in [0, 1], got {self.hypothesis_min_ratio}")
        if not 0.0 <= self.fallback_score <= 1.0:
            raise ValueError(f"fallback_score must lie in [0, 1], got {self.fallback_score}")
        if self.segment_passes < 1:
            raise ValueError(f"segment_passes must be >= 1, got {self.segment_passes}")
        if self.segment_margin_factor < 0:
            raise ValueError(f"segment_margin_factor must be >= 0, got {self.segment_margin_factor}")
        if self.fallback_visibility_ratio < 0:
            raise ValueError(f"fallback_visibility_ratio must be >= 0, got {self.fallback_visibility_ratio}")
        if self.alternative_choice not in ("searched", "refined"):
            raise ValueError(
                f"alternative_choice must be 'searched' or 'refined', got {self.alternative_choice!r}"
            )
        if not 0.0 <= self.alternative_skip_fraction <= 1.0:
            raise ValueError(
                f"alternative_skip_fraction must lie in [0, 1], got {self.alternative_skip_fraction}"
            )
        if not 0.0 <= self.alternative_refine_ratio <= 1.0:
            raise ValueError(
                f"alternative_refine_ratio must lie in [0, 1], got {self.alternative_refine_ratio}"
            )
        if self.track_radius_factor <= 0:
            raise ValueError(f"track_radius_factor must be positive, got {self.track_radius_factor}")
        if not 0.0 < self.track_keep_ratio <= 1.0:
            raise ValueError(f"track_keep_ratio must lie in (0, 1], got {self.track_keep_ratio}")
        if not 0.0 <= self.track_verify_ratio <= 1.0:
            raise ValueError(f"track_verify_ratio must lie in [0, 1], got {self.track_verify_ratio}")
        if self.track_max_frames < 0:
            raise ValueError(f"track_max_frames must be >= 0, got {self.track_max_frames}")
        if not 0.0 <= self.track_min_score <= 1.0:
            raise ValueError(f"track_min_score must lie in [0, 1], got {self.track_min_score}")
        if not 0.0 <= self.track_visibility_rise <= 1.0:
            raise ValueError(f"track_visibility_rise must lie in [0, 1], got {self.track_visibility_rise}")
        if self.bandwidth_factor <= 0:
            raise ValueError(f"bandwidth_factor must be positive, got {self.bandwidth_factor}")
        if self.passes < 1:
            raise ValueError(f"passes must be >= 1, got {self.passes}")
        if self.min_support < 1:
            raise ValueError(f"min_support must be >= 1, got {self.min_support}")
        if self.max_instances < 1:
            raise ValueError(f"max_instances must be >= 1, got {self.max_instances}")
