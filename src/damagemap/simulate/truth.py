"""Reading a simulated flight's ground truth (``SIM/truth/``) for tests and benchmarks.

``cameras.json`` is self-describing (its ``conventions`` block); this module turns it back
into :class:`TrueCamera` objects with the true pixel -> ground homography, and loads the
footprints, flood extent and boundary in the local UTM frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from damagemap.errors import InputError
from damagemap.geo import LocalFrame, feature_geometry, read_geojson
from damagemap.simulate.camera import Camera

CONVENTIONS = {
    "camera_frame": "x right, y down, z forward (optical axis), as OpenCV / COLMAP",
    "world_frame": "local UTM: x = easting, y = northing, z = up (metres, height above mean sea level)",
    "rotation": "R maps world to camera: X_cam = R (X_world - C); t = -R C",
    "pixels": "x right, y down, origin at the top-left corner of the image; pixel (col i, row j) "
    "has its centre at (i + 0.5, j + 0.5) (COLMAP convention)",
    "intrinsics": "K = [[f, 0, cx], [0, f, cy], [0, 0, 1]] in pixels; distortion COLMAP RADIAL: "
    "x_d = x (1 + k1 r^2 + k2 r^4) on normalised coordinates",
    "homography": "pixel_to_ground maps UNDISTORTED pixel (u, v, 1) to local (x, y, 1) on the plane "
    "z = ground_elevation_m (exact for flat ground; with a DEM only approximately); scaled so "
    "|H[2][2]| = 1 with w > 0 exactly for pixels that see the ground in front (w <= 0: sky)",
    "footprint": "ground seen by the full frame, below the horizon and within max_range_m "
    "(horizontal distance from the camera centre)",
    "exif_gps": "the GPS tags written into the JPEG: true centre plus Gaussian error with "
    "gps_sigma_h_m per horizontal axis and gps_sigma_v_m vertically",
}


@dataclass
class TrueCamera:
    """The true pose and optics of one simulated photo."""

    image: str
    width: int
    height: int
    K: NDArray[np.float64]
    k1: float
    k2: float
    #: World (local UTM) -> camera rotation.
    R: NDArray[np.float64]
    #: True centre in the local frame (easting, northing, height) metres.
    center_local: NDArray[np.float64]
    #: True centre (lat, lon, alt).
    center_wgs84: tuple[float, float, float]
    #: What the EXIF GPS says (lat, lon, alt): the true centre plus GPS error.
    exif_gps: tuple[float, float, float]
    time: str
    tilt_deg: float
    azimuth_deg: float
    roll_deg: float
    horizon: bool
    focal_mm: float
    sensor_width_mm: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def stem(self) -> str:
        return Path(self.image).stem

    def camera(self) -> Camera:
        return Camera(
            width=self.width,
            height=self.height,
            f=float(self.K[0, 0]),
            cx=float(self.K[0, 2]),
            cy=float(self.K[1, 2]),
            R=self.R,
            C=self.center_local,
            k1=self.k1,
            k2=self.k2,
        )

    def pixel_to_ground_homography(self, ground_z: float) -> NDArray[np.float64]:
        """True homography: undistorted pixel (u, v, 1) -> local (x, y, 1) on z = ground_z."""
        return self.camera().pixel_to_ground_homography(ground_z)

    def project(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Local world points (N, 3) -> distorted pixel coordinates (N, 2); NaN behind."""
        return self.camera().project(points)[0]

    def to_json(self) -> dict[str, Any]:
        return {
            "image": self.image,
            "width": self.width,
            "height": self.height,
            # COLMAP camera model and its parameter list.
            "model": "RADIAL" if (self.k1 or self.k2) else "SIMPLE_PINHOLE",
            "params": [float(self.K[0, 0]), float(self.K[0, 2]), float(self.K[1, 2])]
            + ([self.k1, self.k2] if (self.k1 or self.k2) else []),
            "K": self.K.tolist(),
            "k1": self.k1,
            "k2": self.k2,
            "R": self.R.tolist(),
            "t": (-self.R @ self.center_local).tolist(),
            "center_local": self.center_local.tolist(),
            "center_wgs84": dict(zip(("lat", "lon", "alt"), self.center_wgs84, strict=True)),
            "exif_gps": dict(zip(("lat", "lon", "alt"), self.exif_gps, strict=True)),
            "time": self.time,
            "tilt_deg": self.tilt_deg,
            "azimuth_deg": self.azimuth_deg,
            "roll_deg": self.roll_deg,
            "horizon": self.horizon,
            "focal_mm": self.focal_mm,
            "sensor_width_mm": self.sensor_width_mm,
            **self.extra,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrueCamera:
        known = {
            "image", "width", "height", "model", "params", "K", "k1", "k2", "R", "t", "center_local",
            "center_wgs84", "exif_gps", "time", "tilt_deg", "azimuth_deg", "roll_deg", "horizon",
            "focal_mm", "sensor_width_mm",
        }  # fmt: skip
        c, g = d["center_wgs84"], d["exif_gps"]
        return cls(
            image=d["image"],
            width=int(d["width"]),
            height=int(d["height"]),
            K=np.asarray(d["K"], float),
            k1=float(d.get("k1", 0.0)),
            k2=float(d.get("k2", 0.0)),
            R=np.asarray(d["R"], float),
            center_local=np.asarray(d["center_local"], float),
            center_wgs84=(float(c["lat"]), float(c["lon"]), float(c["alt"])),
            exif_gps=(float(g["lat"]), float(g["lon"]), float(g["alt"])),
            time=str(d["time"]),
            tilt_deg=float(d["tilt_deg"]),
            azimuth_deg=float(d["azimuth_deg"]),
            roll_deg=float(d["roll_deg"]),
            horizon=bool(d["horizon"]),
            focal_mm=float(d["focal_mm"]),
            sensor_width_mm=float(d["sensor_width_mm"]),
            extra={k: v for k, v in d.items() if k not in known},
        )


@dataclass
class Truth:
    """Everything ``SIM/truth/`` says, in the local frame."""

    root: Path
    epsg: int
    ground_elevation_m: float
    max_range_m: float
    cameras: list[TrueCamera]
    meta: dict[str, Any]

    @property
    def frame(self) -> LocalFrame:
        return LocalFrame(self.epsg)

    def camera(self, image: str) -> TrueCamera:
        """The true camera of a photo by file name (or stem)."""
        stem = Path(image).stem
        for cam in self.cameras:
            if cam.stem == stem:
                return cam
        raise InputError(f"no true camera for {image} in {self.root / 'cameras.json'}")

    def _local(self, name: str) -> list[tuple[dict[str, Any], shapely.Geometry]]:
        frame = self.frame
        out = []
        for feat in read_geojson(self.root / name):
            geom = feature_geometry(feat)
            if geom is not None:
                out.append((feat.get("properties") or {}, frame.geometry_to_local(geom)))
        return out

    def footprints(self) -> dict[str, shapely.Geometry]:
        """True footprints (local) by image name."""
        return {p["image"]: g for p, g in self._local("footprints.geojson")}

    def flood(self) -> shapely.Geometry:
        """True flood extent (local)."""
        return shapely.union_all([g for _, g in self._local("flood.geojson")])

    def boundary(self) -> shapely.Geometry:
        """The simulated area (local)."""
        return shapely.union_all([g for _, g in self._local("boundary.geojson")])

    def mask_path(self, image: str) -> Path:
        return self.root / "masks" / f"{Path(image).stem}.png"


def load_truth(sim_dir: str | Path) -> Truth:
    """Load ``SIM/truth/cameras.json`` (``sim_dir`` is SIM or SIM/truth)."""
    root = Path(sim_dir)
    if (root / "truth" / "cameras.json").exists():
        root = root / "truth"
    path = root / "cameras.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path} not found: is {sim_dir} a simulated flight folder?") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON: {exc}") from None
    return Truth(
        root=root,
        epsg=int(data["epsg"]),
        ground_elevation_m=float(data["ground_elevation_m"]),
        max_range_m=float(data["max_range_m"]),
        cameras=[TrueCamera.from_json(c) for c in data["cameras"]],
        meta={k: v for k, v in data.items() if k != "cameras"},
    )
