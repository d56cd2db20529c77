"""A structured-light / time-of-flight depth noise model: range-dependent axial noise and dropouts.

Conventions: depth images ``(H, W)`` of z in metres, ``0`` = no data (kept as no data).

The model, applied in this order to a clean rendered depth image:

1. **Axial noise**: ``z += N(0, sigma(z)^2)`` with ``sigma(z) = a + b * (z - z0)^2`` (Nguyen, Izadi and
   Lovell, 2012, fitted on a Kinect: ``a = 1.2 mm``, ``b = 1.9 mm / m^2``, ``z0 = 0.4 m``).
2. **Edge dropout**: pixels at a depth discontinuity (a 4-neighbour differs by more than
   ``edge_threshold_m``, or has no data) lose their value with probability ``edge_dropout`` — the mixed
   pixels and shadow band that real sensors invalidate along object outlines.
3. **Random dropout**: any remaining pixel loses its value with probability ``pixel_dropout``.

Real sensors' artefacts, each off by default (the ``hard`` preset's splits predate them and stay
byte-identical; the ``cell`` preset turns them on):

4. **Projector shadow** (``shadow_baseline_m``): a structured-light or active-stereo sensor measures only
   what both the camera and its projector (``baseline`` along the camera's +x) see; the renderer casts the
   projector's rays and the pixels it cannot light lose their value.
5. **Flying pixels** (``flying_pixels``): an outline pixel that kept its value takes, with this
   probability, a depth between its own and its farthest 4-neighbour's (mixed returns).
6. **Holes on dark or shiny patches** (``hole_fraction``): blobs of about ``hole_size_px`` pixels on the
   objects' surfaces (not the bin) lose their value, ``hole_fraction`` of the object pixels in all.
7. **Disparity quantisation** (``disparity_step_px``): depth comes from a disparity ``fx * b / z`` measured
   in steps of this many pixels, so ``z`` is quantised more coarsely with range.

Discontinuities are found on the clean image, so the noise of step 1 does not create false edges.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["NoiseConfig", "apply_depth_noise", "axial_sigma", "blob_mask", "depth_edges"]


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """Parameters of the noise model (metres, probabilities in [0, 1])."""

    sigma_base_m: float = 0.0012
    sigma_quadratic_m: float = 0.0019
    sigma_reference_m: float = 0.4
    edge_threshold_m: float = 0.01
    edge_dropout: float = 0.5
    pixel_dropout: float = 0.005
    shadow_baseline_m: float = 0.0
    flying_pixels: float = 0.0
    hole_fraction: float = 0.0
    hole_size_px: float = 6.0
    disparity_step_px: float = 0.0

    def __post_init__(self) -> None:
        for name in ("edge_dropout", "pixel_dropout", "flying_pixels", "hole_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if self.sigma_base_m < 0 or self.sigma_quadratic_m < 0 or self.edge_threshold_m <= 0:
            raise ValueError("noise sigmas must be >= 0 and edge_threshold_m > 0")
        if self.shadow_baseline_m < 0 or self.disparity_step_px < 0 or self.hole_size_px <= 0:
            raise ValueError("shadow_baseline_m and disparity_step_px must be >= 0 and hole_size_px > 0")
        if self.disparity_step_px > 0 and self.shadow_baseline_m <= 0:
            raise ValueError("disparity_step_px needs the sensor's baseline: set shadow_baseline_m")

    @property
    def artefacts(self) -> bool:
        """Whether any of the real-sensor artefacts (steps 4-7) is on."""
        return (
            self.shadow_baseline_m > 0
            or self.flying_pixels > 0
            or self.hole_fraction > 0
            or self.disparity_step_px > 0
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NoiseConfig:
        return cls(**{k: float(v) for k, v in data.items()})


def axial_sigma(z: npt.ArrayLike, config: NoiseConfig) -> npt.NDArray[np.float64]:
    """Standard deviation (metres) of the axial noise at depth ``z`` (any shape)."""
    zz = np.asarray(z, dtype=np.float64)
    return config.sigma_base_m + config.sigma_quadratic_m * (zz - config.sigma_reference_m) ** 2


def depth_edges(depth: npt.ArrayLike, threshold_m: float) -> npt.NDArray[np.bool_]:
    """Valid pixels with a 4-neighbour more than ``threshold_m`` away in depth, or without data.

    Args:
        depth: ``(H, W)`` depth in metres, ``0`` = no data.

    Returns:
        ``(H, W)`` bool.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {d.shape}")
    valid = d > 0
    # Pad with "no data" so that pixels on the image border next to nothing count as edges too.
    pad = np.pad(d, 1, constant_values=0.0)
    edge = np.zeros(d.shape, dtype=bool)
    centre = pad[1:-1, 1:-1]
    for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dv : dv + d.shape[0], du : du + d.shape[1]]
        edge |= (nb <= 0) | (np.abs(nb - centre) > threshold_m)
    return edge & valid


def _farthest_neighbour(depth: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``(H, W)`` depth of each pixel's farthest valid 4-neighbour (its own depth where none is farther)."""
    pad = np.pad(depth, 1, constant_values=0.0)
    out = depth.copy()
    for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
        out = np.maximum(out, pad[dv : dv + depth.shape[0], du : du + depth.shape[1]])
    return out


def blob_mask(
    shape: tuple[int, int], rng: np.random.Generator, fraction: float, size_px: float, where: npt.ArrayLike
) -> npt.NDArray[np.bool_]:
    """``(H, W)`` blobs of about ``size_px`` pixels covering ``fraction`` of the pixels in ``where``.

    A smoothed white-noise field thresholded at its ``1 - fraction`` quantile over ``where``.
    """
    from scipy.ndimage import gaussian_filter

    inside = np.asarray(where, dtype=bool)
    if fraction <= 0 or not inside.any():
        return np.zeros(shape, dtype=bool)
    field = gaussian_filter(rng.standard_normal(shape), sigma=size_px / 2.0)
    level = np.quantile(field[inside], 1.0 - fraction)
    return inside & (field > level)


def apply_depth_noise(
    depth: npt.ArrayLike,
    rng: np.random.Generator,
    config: NoiseConfig,
    *,
    shadow: npt.ArrayLike | None = None,
    surfaces: npt.ArrayLike | None = None,
    fx: float | None = None,
) -> npt.NDArray[np.float32]:
    """Apply the noise model to a clean depth image.

    Args:
        depth: ``(H, W)`` clean depth in metres, ``0`` = no data.
        rng: the random source.
        config: model parameters.
        shadow: ``(H, W)`` bool, pixels the projector does not light (step 4; from the renderer).
        surfaces: ``(H, W)`` bool, pixels of objects that may have dark or shiny patches (step 6).
        fx: the camera's focal length in pixels (step 7).

    Returns:
        ``(H, W)`` float32 noisy depth, ``0`` = no data (never negative).
    """
    clean = np.asarray(depth, dtype=np.float64)
    if clean.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {clean.shape}")
    valid = clean > 0
    noisy = clean + rng.standard_normal(clean.shape) * axial_sigma(clean, config)
    edges = depth_edges(clean, config.edge_threshold_m)
    drop = edges & (rng.random(clean.shape) < config.edge_dropout)
    drop |= rng.random(clean.shape) < config.pixel_dropout
    # The artefacts draw after the base model, so turning them on leaves its draws as they were.
    if shadow is not None and config.shadow_baseline_m > 0:
        mask = np.asarray(shadow, dtype=bool)
        if mask.shape != clean.shape:
            raise ValueError(f"shadow has shape {mask.shape}, depth has {clean.shape}")
        drop |= mask
    if config.flying_pixels > 0:
        fly = edges & ~drop & (rng.random(clean.shape) < config.flying_pixels)
        far = _farthest_neighbour(clean)
        noisy = np.where(fly, noisy + rng.random(clean.shape) * (far - clean), noisy)
    if config.hole_fraction > 0:
        where = valid if surfaces is None else np.asarray(surfaces, dtype=bool)
        if where.shape != clean.shape:
            raise ValueError(f"surfaces has shape {where.shape}, depth has {clean.shape}")
        drop |= blob_mask(clean.shape, rng, config.hole_fraction, config.hole_size_px, where)
    if config.disparity_step_px > 0:
        if fx is None or fx <= 0:
            raise ValueError("disparity quantisation needs the camera's focal length fx > 0")
        fb = fx * config.shadow_baseline_m
        with np.errstate(divide="ignore", invalid="ignore"):
            disparity = np.rint(fb / noisy / config.disparity_step_px) * config.disparity_step_px
            noisy = np.where(disparity > 0, fb / disparity, 0.0)
    keep = valid & ~drop & (noisy > 0)
    return np.where(keep, noisy, 0.0).astype(np.float32)
