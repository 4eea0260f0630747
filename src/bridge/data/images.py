"""Image pre-processing in plain torch: resize, the paper's colour jitter, gripper-body masking.

No torchvision (it does not load on this machine's CPU torch); the jitter follows torchvision's
definitions (brightness/contrast/saturation as blends, hue as a rotation in HSV) with the paper's
values, applied with probability 0.9 to training samples only, the same factors for every frame of
one sample.  The mask blacks out the gripper body so a policy cannot tell the handheld gripper from
the robot's (paper appendix, "Image Masking").
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from bridge.atomic_io import atomic_open
from bridge.errors import ConfigError


@dataclass(frozen=True)
class JitterConfig:
    brightness: float = 0.1
    contrast: float = 0.1
    saturation: float = 0.05
    hue: float = 0.05
    p: float = 0.9


def resize(x: torch.Tensor, size: int | tuple[int, int]) -> torch.Tensor:
    """Bilinear (antialiased when shrinking) resize of (N, 3, H, W) to ``size`` (square if int)."""
    hw = (size, size) if isinstance(size, int) else tuple(size)
    if tuple(x.shape[-2:]) == hw:
        return x
    shrink = hw[0] < x.shape[-2] or hw[1] < x.shape[-1]
    return F.interpolate(x, size=hw, mode="bilinear", align_corners=False, antialias=shrink)


_LUMA = np.array([0.299, 0.587, 0.114])


def _gray(x: torch.Tensor) -> torch.Tensor:
    return (0.299 * x[..., 0:1, :, :] + 0.587 * x[..., 1:2, :, :] + 0.114 * x[..., 2:3, :, :])


def apply_color_matrix(x: torch.Tensor, A: np.ndarray, b: np.ndarray | torch.Tensor) -> torch.Tensor:
    """y = clamp(A @ rgb + b) per pixel for (..., 3, H, W); ``b`` is (3,) or (..., 3) per image."""
    A_t = torch.as_tensor(np.asarray(A), dtype=x.dtype)
    b_t = torch.as_tensor(np.asarray(b), dtype=x.dtype)
    y = torch.einsum("ij,...jhw->...ihw", A_t, x) + b_t[..., :, None, None]
    return y.clamp_(0.0, 1.0)


def brightness_matrix(f: float) -> tuple[np.ndarray, np.ndarray]:
    return np.eye(3) * f, np.zeros(3)


def saturation_matrix(f: float) -> tuple[np.ndarray, np.ndarray]:
    """Blend with the grey (luma) image: f*x + (1-f)*gray(x)."""
    return f * np.eye(3) + (1.0 - f) * np.outer(np.ones(3), _LUMA), np.zeros(3)


def hue_matrix(shift: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate chroma about the grey axis by ``shift`` turns (greys stay grey)."""
    theta = 2.0 * np.pi * shift
    u = np.full(3, 1.0 / np.sqrt(3.0))
    ux = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    A = np.cos(theta) * np.eye(3) + np.sin(theta) * ux + (1.0 - np.cos(theta)) * np.outer(u, u)
    return A, np.zeros(3)


def adjust_brightness(x: torch.Tensor, f: float) -> torch.Tensor:
    return apply_color_matrix(x, *brightness_matrix(f))


def adjust_contrast(x: torch.Tensor, f: float) -> torch.Tensor:
    """Blend with the mean grey level of each image: f*x + (1-f)*mean(gray(x))."""
    mean = _gray(x).mean(dim=(-3, -2, -1), keepdim=True)
    return (f * x + (1.0 - f) * mean).clamp_(0.0, 1.0)


def adjust_saturation(x: torch.Tensor, f: float) -> torch.Tensor:
    return apply_color_matrix(x, *saturation_matrix(f))


def adjust_hue(x: torch.Tensor, shift: float) -> torch.Tensor:
    return apply_color_matrix(x, *hue_matrix(shift))


_MATRICES = {"brightness": brightness_matrix, "saturation": saturation_matrix, "hue": hue_matrix}


def jitter_params(cfg: JitterConfig, generator: torch.Generator | None = None) -> list[tuple[str, float]] | None:
    """Draw one jitter: None (not applied, probability 1-p) or the ops in random order with factors."""
    u = torch.rand(5, generator=generator).tolist()
    if u[0] >= cfg.p:
        return None
    ops = [
        ("brightness", 1.0 + cfg.brightness * (2 * u[1] - 1)),
        ("contrast", 1.0 + cfg.contrast * (2 * u[2] - 1)),
        ("saturation", 1.0 + cfg.saturation * (2 * u[3] - 1)),
        ("hue", cfg.hue * (2 * u[4] - 1)),
    ]
    return [ops[j] for j in torch.randperm(4, generator=generator).tolist()]


def color_jitter(x: torch.Tensor, cfg: JitterConfig = JitterConfig(), generator: torch.Generator | None = None,
                 params: list[tuple[str, float]] | None = None) -> torch.Tensor:
    """Random brightness/contrast/saturation/hue (random order) with probability ``cfg.p``; one draw
    for the whole tensor, so all frames of a sample change alike.

    The four ops are affine in RGB, so they are composed into one 3x3 matrix + offset and applied in
    a single pass with one final clamp (torchvision clamps after each op; with factors this small
    the results differ only at saturated pixels).  Contrast blends towards the mean grey of each
    image, tracked exactly through the composition.
    """
    if params is None:
        params = jitter_params(cfg, generator)
        if params is None:
            return x
    mean_rgb = x.mean(dim=(-2, -1)).double().numpy()  # (..., 3)
    A, b = np.eye(3), np.zeros(mean_rgb.shape)
    for name, f in params:
        if name == "contrast":
            grey = ((mean_rgb @ A.T + b) @ _LUMA)[..., None]
            A, b = f * A, f * b + (1.0 - f) * grey
        else:
            M, c = _MATRICES[name](f)
            A, b = M @ A, b @ M.T + c
    return apply_color_matrix(x, A, b)


class ImageMask:
    """A boolean mask (True = gripper body, blacked out), kept at source resolution and resized."""

    def __init__(self, mask: np.ndarray):
        mask = np.asarray(mask)
        if mask.ndim == 3:
            mask = mask[..., 0] if mask.shape[-1] in (1, 3, 4) else mask
        if mask.ndim != 2:
            raise ConfigError(f"image mask must be a 2-D boolean image, got shape {mask.shape}")
        self.mask = mask.astype(bool)
        self._cache: dict[tuple[int, int], torch.Tensor] = {}

    @classmethod
    def from_polygons(cls, polygons: Sequence[Sequence[Sequence[float]]],
                      size: tuple[int, int] = (512, 512)) -> ImageMask:
        """Polygons of (x, y) vertices in normalised image coordinates (0..1, origin top-left)."""
        h, w = size
        ys, xs = (np.mgrid[0:h, 0:w] + 0.5)
        pts_x, pts_y = xs / w, ys / h
        mask = np.zeros((h, w), dtype=bool)
        for poly in polygons:
            poly = np.asarray(poly, dtype=np.float64)
            if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
                raise ConfigError(f"mask polygon needs >= 3 (x, y) vertices, got shape {poly.shape}")
            mask |= _inside(pts_x, pts_y, poly)
        return cls(mask)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> ImageMask:
        """``.json`` ``{"polygons": [[[x, y], ...], ...]}`` (normalised coords), ``.npy`` or ``.png`` image."""
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"{path}: no such mask file")
        if path.suffix == ".json":
            d = json.loads(path.read_text())
            if "polygons" not in d:
                raise ConfigError(f"{path}: mask JSON needs a 'polygons' list")
            return cls.from_polygons(d["polygons"], tuple(d.get("size", (512, 512))))
        if path.suffix == ".npy":
            return cls(np.load(path))
        import imagecodecs

        img = imagecodecs.imread(str(path))
        return cls(img > (img.max() / 2 if img.dtype != bool else 0))

    def save(self, path: str | os.PathLike) -> Path:
        """The mask at source resolution as a black/white ``.png`` (white = masked) that
        :meth:`from_file` reads back exactly: a checkpoint carries the mask it was trained with."""
        import imagecodecs

        path = Path(path)
        if path.suffix != ".png":
            raise ConfigError(f"{path}: a saved image mask is a .png file")
        with atomic_open(path, "wb") as f:
            f.write(imagecodecs.png_encode(self.mask.astype(np.uint8) * 255))
        return path

    def equals(self, other: ImageMask | None) -> bool:
        return other is not None and np.array_equal(self.mask, other.mask)

    def at(self, hw: tuple[int, int]) -> torch.Tensor:
        """The mask at ``hw`` as a float keep-map (1 = keep, 0 = masked), shape (1, H, W)."""
        hw = tuple(int(v) for v in hw)
        if hw not in self._cache:
            m = torch.as_tensor(self.mask, dtype=torch.float32)[None, None]
            m = F.interpolate(m, size=hw, mode="nearest")[0]
            self._cache[hw] = 1.0 - m
        return self._cache[hw]

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.at(x.shape[-2:])


def _inside(px: np.ndarray, py: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule point-in-polygon, vectorised over points."""
    inside = np.zeros(px.shape, dtype=bool)
    x0, y0 = poly[-1]
    for x1, y1 in poly:
        crosses = (y1 > py) != (y0 > py)
        xint = (x0 - x1) * (py - y1) / np.where(y0 == y1, 1e-12, y0 - y1) + x1
        inside ^= crosses & (px < xint)
        x0, y0 = x1, y1
    return inside


class ImageTransform:
    """Frames (Ti, H, W, 3) -> float (Ti, 3, h, w) in [0, 1]: resize, [jitter if train], [mask].

    The one image path of training (the sampler) and run time (the policy processor, ``train=False``).
    uint8 frames are resized as uint8 (the fast antialiased path) and then scaled; float frames are
    taken as already in [0, 1].
    """

    def __init__(self, size: int | tuple[int, int] | None = None, jitter: JitterConfig | None = JitterConfig(),
                 mask: ImageMask | None = None):
        self.size = size
        self.jitter = jitter
        self.mask = mask

    def __call__(self, frames: np.ndarray | torch.Tensor, train: bool = False) -> torch.Tensor:
        x = torch.as_tensor(frames) if isinstance(frames, np.ndarray) else frames
        x = x.movedim(-1, -3)  # (..., 3, H, W), a channels-last view: no copy
        if x.dtype == torch.uint8:
            if self.size is not None:
                x = resize(x, self.size)  # on uint8: the fast antialiased path
            x = x.to(torch.float32).div_(255.0)
        else:
            x = x.to(torch.float32, copy=True)  # never scale the caller's array in place below
            if self.size is not None:
                x = resize(x, self.size)
        if train and self.jitter is not None:
            x = color_jitter(x, self.jitter)
        if self.mask is not None:
            x = self.mask.apply(x)
        return x.contiguous()
