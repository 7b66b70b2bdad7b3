"""Training-time augmentation in torch (no torchvision): colour jitter and horizontal flip.

The colour jitter reproduces torchvision's ``ColorJitter`` as the reference uses it
(brightness, contrast, saturation factors in [1 - 0.2, 1 + 0.2], hue shift in [-0.1, 0.1],
applied in a random order), with the parameters drawn once per sample so every frame of a
snippet gets the same jitter. Randomness comes only from the ``torch.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

_GRAY = (0.2989, 0.587, 0.114)  # ITU-R 601 luma, as torchvision's rgb_to_grayscale


@dataclass(frozen=True)
class ColorJitter:
    """One draw of jitter parameters; ``order`` is a permutation of (0 brightness, 1 contrast,
    2 saturation, 3 hue)."""

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0
    order: tuple[int, ...] = (0, 1, 2, 3)

    @classmethod
    def sample(cls, generator: torch.Generator | None = None, brightness: float = 0.2, contrast: float = 0.2,
               saturation: float = 0.2, hue: float = 0.1) -> "ColorJitter":
        """Draw factors uniformly in [1 - x, 1 + x] (hue in [-hue, hue]) and a random order."""
        u = torch.rand(4, generator=generator, dtype=torch.float64).tolist()
        order = tuple(torch.randperm(4, generator=generator).tolist())
        return cls(1 - brightness + 2 * brightness * u[0], 1 - contrast + 2 * contrast * u[1],
                   1 - saturation + 2 * saturation * u[2], -hue + 2 * hue * u[3], order)

    def __call__(self, image: torch.Tensor) -> torch.Tensor:
        """image: (..., 3, H, W) RGB in [0, 1] -> jittered copy, same shape, in [0, 1]."""
        ops = (lambda x: adjust_brightness(x, self.brightness), lambda x: adjust_contrast(x, self.contrast),
               lambda x: adjust_saturation(x, self.saturation), lambda x: adjust_hue(x, self.hue))
        for k in self.order:
            image = ops[k](image)
        return image


def grayscale(image: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) RGB -> (..., 1, H, W) luma."""
    r, g, b = image.unbind(-3)
    return (_GRAY[0] * r + _GRAY[1] * g + _GRAY[2] * b).unsqueeze(-3)


def _blend(a: torch.Tensor, b: torch.Tensor, ratio: float) -> torch.Tensor:
    return (ratio * a + (1.0 - ratio) * b).clamp(0.0, 1.0)


def adjust_brightness(image: torch.Tensor, factor: float) -> torch.Tensor:
    """``clamp(factor * image)``. image: (..., 3, H, W) in [0, 1]."""
    return _blend(image, torch.zeros_like(image), factor)


def adjust_contrast(image: torch.Tensor, factor: float) -> torch.Tensor:
    """Blend with the mean luma of each image. image: (..., 3, H, W) in [0, 1]."""
    mean = grayscale(image).mean(dim=(-3, -2, -1), keepdim=True)
    return _blend(image, mean, factor)


def adjust_saturation(image: torch.Tensor, factor: float) -> torch.Tensor:
    """Blend with the per-pixel luma. image: (..., 3, H, W) in [0, 1]."""
    return _blend(image, grayscale(image), factor)


def rgb_to_hsv(image: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) RGB in [0, 1] -> HSV with H, S, V in [0, 1]."""
    r, g, b = image.unbind(-3)
    maxc, _ = image.max(dim=-3)
    minc, _ = image.min(dim=-3)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    d = delta.clamp_min(1e-12)
    h = torch.where(maxc == r, ((g - b) / d) % 6.0,
                    torch.where(maxc == g, (b - r) / d + 2.0, (r - g) / d + 4.0))
    h = torch.where(delta > 0, h / 6.0, torch.zeros_like(h)) % 1.0
    return torch.stack([h, s, maxc], dim=-3)


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) HSV in [0, 1] -> RGB in [0, 1]."""
    h, s, v = hsv.unbind(-3)
    k = lambda n: (n + h * 6.0) % 6.0  # noqa: E731 - the standard closed form f(n) = v - v s max(0, min(k, 4-k, 1))
    f = lambda n: v - v * s * torch.clamp(torch.minimum(k(n), 4.0 - k(n)), 0.0, 1.0)  # noqa: E731
    return torch.stack([f(5.0), f(3.0), f(1.0)], dim=-3)


def adjust_hue(image: torch.Tensor, shift: float) -> torch.Tensor:
    """Rotate the hue by ``shift`` turns (in [-0.5, 0.5]). image: (..., 3, H, W) in [0, 1]."""
    if shift == 0:
        return image
    hsv = rgb_to_hsv(image)
    h = (hsv[..., 0:1, :, :] + shift) % 1.0
    return hsv_to_rgb(torch.cat([h, hsv[..., 1:, :, :]], dim=-3)).clamp(0.0, 1.0)


def hflip(x: torch.Tensor) -> torch.Tensor:
    """Mirror the last (width) axis: pixel u -> W - 1 - u."""
    return torch.flip(x, dims=(-1,))
