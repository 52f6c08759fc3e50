"""Training augmentation of the `cnn` segmenter: image (BGR uint8) + labels -> a random variant at
the model's input size. Pure numpy/OpenCV, driven by a numpy Generator (reproducible by seed).

Geometry is one remap: a random crop (scale, aspect, position), tilt (roll), radial lens distortion
and a horizontal flip. Photometry: exposure and gamma, white balance, contrast and saturation, haze
towards a bright airlight, a glare blob, blur, sensor noise, JPEG re-encoding, rarely grey
(infrared-like) frames, inverted with probability `invert_p` (thermal cameras show either polarity)
and, with probability `night_p`, night frames (dark, tinted, lit spots).
Labels follow the geometry (nearest); pixels from outside the photo are IGNORE.
"""

from __future__ import annotations

import cv2
import numpy as np

from companion.vision.segment.base import IGNORE


def geometry_maps(
    rng: np.random.Generator, src_wh: tuple[int, int], out_wh: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y) float32 (out_h, out_w): source pixel of every output pixel."""
    (sw, sh), (ow, oh) = src_wh, out_wh
    scale = np.sqrt(rng.uniform(0.45, 1.0))  # crop side fraction
    aspect = np.exp(rng.uniform(-0.15, 0.15))
    cw, ch = min(1.0, scale * aspect), min(1.0, scale / aspect)
    cx, cy = rng.uniform(cw / 2, 1 - cw / 2), rng.uniform(ch / 2, 1 - ch / 2)
    roll = np.radians(rng.normal(0.0, 6.0)) if rng.random() < 0.7 else 0.0
    k1 = rng.uniform(-0.25, 0.2) if rng.random() < 0.5 else 0.0
    u, v = np.meshgrid((np.arange(ow) + 0.5) / ow - 0.5, (np.arange(oh) + 0.5) / oh - 0.5)
    if rng.random() < 0.5:
        u = -u
    r2 = (u * 2) ** 2 + (v * 2) ** 2
    u, v = u * (1 + k1 * r2 / 2), v * (1 + k1 * r2 / 2)
    # rotate in square pixels of the source crop
    x, y = u * cw * sw, v * ch * sh
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x - s * y, s * x + c * y
    return (x + cx * sw).astype(np.float32), (y + cy * sh).astype(np.float32)


def night(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """A night variant of a float RGB image in [0, 1]: 5-30 % of the light, a sodium or blue tint,
    a lifted black level and a few bright lamp spots (harbour lights and their reflections)."""
    h, w = img.shape[:2]
    tint = np.array([0.75, 0.95, 1.25]) if rng.random() < 0.5 else np.array([1.2, 0.95, 0.7])
    img = img * rng.uniform(0.05, 0.3) * tint.astype(np.float32) + rng.uniform(0.0, 0.05)
    yy, xx = np.ogrid[:h, :w]
    for _ in range(int(rng.integers(0, 6))):
        cy, cx, sigma = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(0.003, 0.02) * w
        img = img + rng.uniform(0.5, 1.0) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sigma**2))[..., None]
    return img


def photometric(
    rng: np.random.Generator, image_bgr: np.ndarray, night_p: float = 0.0, invert_p: float = 0.0
) -> np.ndarray:
    """A random photometric variant of a BGR uint8 image (night frames with probability night_p,
    grey ones inverted with probability invert_p; at 0 no random draw is spent on either, so
    earlier seeds give the same variants)."""
    img = image_bgr.astype(np.float32) / 255.0
    h, w = img.shape[:2]
    if rng.random() < 0.8:  # exposure, gamma
        img = np.clip(img * np.exp(rng.normal(0.0, 0.35)), 0, 1) ** np.exp(rng.normal(0.0, 0.25))
    if rng.random() < 0.6:  # white balance
        img = img * np.exp(rng.normal(0.0, 0.1, 3)).astype(np.float32)
    if rng.random() < 0.5:  # contrast, saturation
        grey = img.mean(axis=2, keepdims=True)
        img = grey + (img - grey) * rng.uniform(0.3, 1.5)
        img = img.mean() + (img - img.mean()) * rng.uniform(0.6, 1.3)
    if rng.random() < 0.35:  # haze: strongest at a random row (the horizon), fading away from it
        row = rng.uniform(0.2, 0.7) * h
        fade = np.exp(-(((np.arange(h) - row) / (rng.uniform(0.1, 0.5) * h)) ** 2))[:, None, None]
        airlight = rng.uniform(0.7, 1.0) * np.array([1.0, 1.0, 1.0]) * np.exp(rng.normal(0.0, 0.05, 3))
        a = rng.uniform(0.2, 0.7) * fade
        img = img * (1 - a) + airlight * a
    if rng.random() < 0.25:  # glare blob (sun, specular reflections)
        cy, cx, sigma = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(0.03, 0.25) * w
        yy, xx = np.ogrid[:h, :w]
        img = img + rng.uniform(0.3, 1.0) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sigma**2))[..., None]
    if night_p > 0 and rng.random() < night_p:
        img = night(rng, img)
    if rng.random() < 0.1:  # grey, infrared-like
        img = np.repeat(img.mean(axis=2, keepdims=True), 3, axis=2)
        if invert_p > 0 and rng.random() < invert_p:
            img = 1.0 - np.clip(img, 0, 1)
    img = np.clip(img, 0, 1)
    if rng.random() < 0.3:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.8))
    if rng.random() < 0.4:
        img = img + rng.normal(0.0, rng.uniform(0.01, 0.05), img.shape).astype(np.float32)
    out = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    if rng.random() < 0.4:
        _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(25, 95))])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


def augment(
    rng: np.random.Generator,
    image_bgr: np.ndarray,
    labels: np.ndarray,
    out_wh: tuple[int, int],
    night_p: float = 0.0,
    invert_p: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A random variant of (image, labels) at out_wh = (width, height)."""
    h, w = labels.shape
    map_x, map_y = geometry_maps(rng, (w, h), out_wh)
    image = cv2.remap(image_bgr, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    out_labels = cv2.remap(labels, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=IGNORE)
    return photometric(rng, image, night_p, invert_p), out_labels
