"""Minimal pinhole camera with radial-tangential distortion (OpenCV / Kalibr 'radtan')."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

# p_flu = R_FLU_OPTICAL @ p_optical: optical frame x right, y down, z forward; camera body FLU.
R_FLU_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class PinholeCamera:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # k1, k2, p1, p2

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> PinholeCamera:
        """Distortion-free camera with square pixels and the principal point at the image centre."""
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    @classmethod
    def from_kalibr(cls, path: str | Path, key: str = "cam0") -> PinholeCamera:
        """Read a Kalibr camchain YAML (pinhole-radtan)."""
        cam = yaml.safe_load(Path(path).read_text())[key]
        if cam.get("camera_model", "pinhole") != "pinhole" or cam.get("distortion_model", "radtan") != "radtan":
            raise ValueError(f"{path}:{key}: only pinhole-radtan cameras are supported")
        fx, fy, cx, cy = cam["intrinsics"]
        width, height = cam["resolution"]
        return cls(fx, fy, cx, cy, int(width), int(height), tuple(cam.get("distortion_coeffs", [0, 0, 0, 0])))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def undistort_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> undistorted normalised image coordinates (N, 2) (x/z, y/z)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        return cv2.undistortPoints(uv, self.K, np.asarray(self.dist, dtype=np.float64)).reshape(-1, 2)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels -> pixels of the ideal distortion-free camera with the same K."""
        xy = self.undistort_normalized(uv)
        return np.column_stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy])

    def project(self, p_optical: np.ndarray) -> np.ndarray:
        """Points (N, 3) in the optical frame (z > 0) -> distorted pixels (N, 2)."""
        p = np.asarray(p_optical, dtype=np.float64).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K, np.asarray(self.dist, dtype=np.float64))
        return uv.reshape(-1, 2)
