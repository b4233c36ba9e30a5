"""The tuning of candidate verification and ICP refinement (methods/refine.py, verify.py) in one record.

:class:`VerifyConfig` holds every constant those stages are tuned by; values that follow from others are
properties, so changing one field moves what depends on it (the mask pull's exchange rate follows the
ranking's weights). The defaults are what docs/EXPERIMENTS.md measured. Light on purpose: the CLI reads its
help texts from it without loading Open3D or torch.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class VerifyConfig:
    """Verification and refinement constants; distances in mm, image distances in px."""

    # the distance every stage is scaled by: correspondences of the final alignment, the ranking's cap (half
    # of it) and the occluder tolerance of the silhouette
    max_distance_mm: float = 20.0
    # coarse stage: every candidate at once, on a subset of the scene
    coarse_points: int = 128  # scene points aligned (all starts together)
    coarse_scales: tuple[float, ...] = (2.0, 1.0)  # one stage per scale, × max_distance_mm
    coarse_iterations: int = 6  # point-to-plane steps per stage (at most)
    # ranking
    rank_points: int = 256  # scene points that rank the coarse poses (the picks' final ranking uses all)
    duplicate_deg: float = 5.0  # poses closer than this and duplicate_rel × diameter count once
    duplicate_rel: float = 0.05
    keep: int = 3  # best-ranked coarse poses refined on every scene point
    silhouette_samples: int = 2000  # model samples projected into the view …
    silhouette_voxel_rel: float = 1.0 / 200.0  # … at this voxel, × diameter
    silhouette_radius_px: float = 5.0  # off the mask by this much or more: the full penalty
    silhouette_weight: float = 4.0  # the silhouette term's weight against the truncated mean distance
    free_space_weight: float = 1.0  # the free-space term's weight (Silhouette.free_space; 1, 2, 4 tried)
    free_space_inset_px: float = 3.0  # only mask pixels this far inside its border count
    # colour (ColourMatch), when the view has an image and the model colours: 0 turns it off
    colour_weight: float = 1.0  # weight of (1 − colour correlation) / 2 against the truncated mean distance
    colour_blur_px: float = 1.5  # the image is blurred by this (Gaussian σ) before it is compared
    colour_inset_px: float = 1.0  # only mask pixels this far inside its border are compared
    colour_samples: int = 8000  # model samples whose colours are compared (a print is finer than an outline)
    colour_std_floor: float = 0.1  # a model chromaticity channel varying less (std) weighs less: no print
    colour_turned: int = 1  # the best-ranked picks whose turns (methods/turns.py) are tried
    colour_turn_margin: float = 0.1  # a turn must beat its pick by this in colour correlation
    colour_axis_step_deg: float = 30.0  # turns about a continuous axis tried in this step …
    colour_sweep_deg: tuple[float, ...] = (10.0, 5.0, 2.5)  # … then the pick turned by ± each, in order
    # a model whose chromaticity varies less than this (std over its samples, mean of the channels) has no
    # print in hue to match: no colour term (one-colour objects: a turn picked on noise)
    colour_min_chroma_std: float = 0.03
    # a model with less chromaticity std than this but log luminance varying by colour_luma_min_std (std over
    # its samples) is matched in log luminance instead (black on white: a print chromaticity drops)
    colour_luma_max_chroma_std: float = 0.055
    colour_luma_min_std: float = 0.9
    colour_luma_std_floor: float = 0.1  # colour_std_floor of the luminance match
    # fine stage: the picks on every scene point
    fine_scale: float = 1.0  # × max_distance_mm: the picks' batched point-to-plane alignment
    fine_iterations: int = 10  # its steps (at most)
    l1_floor: float = 2.0  # mm (px for the mask): residuals below it weigh as it (L1 reweighting; 1–3 tried)
    pull_max_px: float = 10.0  # samples farther off the mask are not pulled (a wrong pose, not a drift)
    polish_scale: float = 0.5  # × max_distance_mm: the Open3D ICP that ends refinement when no view is known
    polish_iterations: int = 30  # its iterations (at most)
    # the Gauss-Newton steps of every batched alignment (verify.align_batch)
    step_damping: float = 1e-6  # × mean diagonal of each normal matrix: one planar face leaves 3 motions free
    step_tol_rad: float = 1e-6  # a stage ends when no pose turns by more and …
    step_tol_mm: float = 1e-4  # … moves by more in a step
    min_pairs: int = 6  # a start with fewer pairs in a stage keeps its pose
    # the starts a method hands to verification
    # ``icp --hypotheses 24``'s own alignment of its starts, × diameter: they are placed already, so it begins
    # nearer than the single start's (0.25, 0.1, 0.05), which pulled rotated starts into wrong basins
    starts_scales_rel: tuple[float, ...] = (0.2, 0.1)
    # a learned method's pose turned less than this from its hypothesis is not verified on its own (unless it
    # is the pose): its hypothesis, placed behind the centroid, verifies as well at less cost
    unturned_deg: float = 5.0

    def __post_init__(self) -> None:
        if self.keep < 1:
            raise ValueError(f"keep must be at least 1, got {self.keep}")

    @property
    def rank_cap_mm(self) -> float:
        """Each scene point's distance to the model is truncated here in the ranking cost."""
        return self.max_distance_mm / 2

    @property
    def coarse_distances_mm(self) -> tuple[float, ...]:
        """The coarse stages' correspondence distances."""
        return tuple(s * self.max_distance_mm for s in self.coarse_scales)

    @property
    def fine_distance_mm(self) -> float:
        return self.fine_scale * self.max_distance_mm

    @property
    def polish_distance_mm(self) -> float:
        return self.polish_scale * self.max_distance_mm

    @property
    def pull_weight(self) -> float:
        """The mask pull's weight (verify.MaskPull), the ranking cost's own exchange rate: a visible sample a
        pixel off the mask weighs this × (scene points) / (visible samples) mm of surface distance, i.e.
        silhouette_weight × rank_cap_mm / silhouette_radius_px (8 at the defaults)."""
        return self.silhouette_weight * self.rank_cap_mm / self.silhouette_radius_px
