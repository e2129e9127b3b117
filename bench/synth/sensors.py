"""LiDAR sensor presets: beam layout, azimuth sampling, range and noise of a spinning LiDAR.

A :class:`SensorPreset` is all the ray caster needs to know about a sensor. Rays leave the
sensor origin (the LiDAR frame's origin: x forward, y left, z up); the ground lies
``mount_height`` metres below it. Each frame casts ``len(elevations_deg) x n_columns`` rays
over the front sector ``[-azimuth_fov_deg / 2, +azimuth_fov_deg / 2]`` around +x.

Why a front sector and not a full turn: KITTI labels only what the front camera sees
(about +-41 deg horizontally) and detectors train on the camera-FOV crop (OpenPCDet's
``velodyne_reduced``), so rays behind the car would cost time and never be used. The default
162 deg sector keeps a margin around the camera for truncated objects and gives the HDL-64E
64 x 2025 = 129,600 rays a frame (the issue's "~130k rays"). Set ``azimuth_fov_deg=360`` for a
full revolution.

Presets:

* ``hdl64`` - KITTI's Velodyne HDL-64E: 64 beams from +2.0 deg to -24.9 deg (upper block of 32
  at ~1/3 deg spacing down to -8.33 deg, lower block of 32 at ~1/2 deg spacing, as the device
  is built), 0.08 deg azimuth step, 120 m, mounted 1.73 m above the road, ~2 cm range noise.
  The 0.08 deg step is finer than KITTI's frames: about 2.2x their density.
* ``hdl64_10hz`` - the same sensor at the density of KITTI's frames: 0.1728 deg azimuth step,
  2,083 firings per beam and turn: the HDL-64E spinning at 10 Hz, as KITTI recorded it (its
  ~1.3 million points/s over 64 beams at 10 Hz are ~2,030 a beam and turn, 0.177 deg). The
  default dataset's sensor.
* ``ugv32`` - the Pillar-Bin paper's UGV LiDAR: 32 beams evenly from +10 deg to -30 deg,
  0.2 deg azimuth step, 100 m, +-3 cm range accuracy, 10 Hz. Its mount height is not in the
  paper; we assume 1.0 m (a small UGV's roof) and say so here.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np


def _hdl64_elevations() -> tuple[float, ...]:
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.9, 32)
    return tuple(float(v) for v in np.concatenate([upper, lower]))


@dataclass(frozen=True)
class SensorPreset:
    """A spinning LiDAR (angles in degrees, distances in metres).

    name:               preset name, e.g. 'hdl64'.
    elevations_deg:     beam elevation angles (any order; +up).
    azimuth_step_deg:   horizontal angle between successive firings of one beam.
    azimuth_fov_deg:    width of the cast sector centred on +x (360 = full turn).
    max_range:          returns beyond this are lost.
    min_range:          returns nearer than this are dropped (the sensor's blind zone).
    mount_height:       height of the optical centre above the road under it.
    range_noise_std:    1-sigma Gaussian range error along the ray.
    dropout:            probability that any return is lost (spurious misses).
    far_dropout:        extra loss probability at max_range for a black target, falling with
                        range squared and with target reflectivity (weak returns vanish first).
    intensity_noise_std: 1-sigma noise added to the [0, 1] reflectance.
    rate_hz:            rotation rate (documentation; a frame is one sweep).
    """

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_step_deg: float
    azimuth_fov_deg: float = 162.0
    max_range: float = 120.0
    min_range: float = 0.9
    mount_height: float = 1.73
    range_noise_std: float = 0.02
    dropout: float = 0.02
    far_dropout: float = 0.5
    intensity_noise_std: float = 0.02
    rate_hz: float = 10.0

    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def n_columns(self) -> int:
        """Azimuth firings per frame over the cast sector."""
        return int(round(self.azimuth_fov_deg / self.azimuth_step_deg))

    @property
    def n_rays(self) -> int:
        return self.n_beams * self.n_columns

    def with_overrides(self, **overrides: Any) -> "SensorPreset":
        """A copy with some fields changed; unknown keys raise ``KeyError`` naming the key."""
        unknown = sorted(set(overrides) - set(self.__dataclass_fields__))
        if unknown:
            raise KeyError(f"sensor override(s) {unknown} are not SensorPreset fields; "
                           f"known: {sorted(self.__dataclass_fields__)}")
        if "elevations_deg" in overrides:
            overrides["elevations_deg"] = tuple(float(v) for v in overrides["elevations_deg"])
        return replace(self, **overrides)


HDL64 = SensorPreset(name="hdl64", elevations_deg=_hdl64_elevations(), azimuth_step_deg=0.08,
                     max_range=120.0, mount_height=1.73, range_noise_std=0.02, rate_hz=10.0)
UGV32 = SensorPreset(name="ugv32", elevations_deg=tuple(float(v) for v in np.linspace(10.0, -30.0, 32)),
                     azimuth_step_deg=0.2, max_range=100.0, mount_height=1.0, range_noise_std=0.03,
                     rate_hz=10.0)
HDL64_10HZ = replace(HDL64, name="hdl64_10hz", azimuth_step_deg=0.1728)
SENSORS: dict[str, SensorPreset] = {s.name: s for s in (HDL64, HDL64_10HZ, UGV32)}


def get_sensor(name: str, **overrides: Any) -> SensorPreset:
    """The preset called ``name`` ('hdl64', 'hdl64_10hz' or 'ugv32'), optionally with fields overridden."""
    if name not in SENSORS:
        raise KeyError(f"unknown sensor {name!r}; presets: {sorted(SENSORS)}")
    return SENSORS[name].with_overrides(**overrides) if overrides else SENSORS[name]


@dataclass(frozen=True)
class RayGrid:
    """The rays of one sweep, row-major (beam row, azimuth column).

    elevations: (R,) radians, ascending.
    azimuths:   (C,) radians, ascending, column centres of the sector.
    directions: (R * C, 3) float32 unit vectors in the LiDAR frame; ray id = row * C + col.
    directions_t: (3, R * C) the same, transposed (contiguous rows for the ray caster).
    """

    elevations: np.ndarray
    azimuths: np.ndarray
    directions: np.ndarray = field(repr=False)
    directions_t: np.ndarray = field(repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.elevations), len(self.azimuths)


@functools.lru_cache(maxsize=16)
def ray_grid(sensor: SensorPreset) -> RayGrid:
    """The (cached) ray directions of ``sensor``."""
    elev = np.sort(np.radians(np.asarray(sensor.elevations_deg, dtype=np.float64)))
    step = np.radians(sensor.azimuth_step_deg)
    half = np.radians(sensor.azimuth_fov_deg) / 2
    az = -half + (np.arange(sensor.n_columns) + 0.5) * step
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    dirs = np.stack([ce * np.cos(az)[None, :], ce * np.sin(az)[None, :],
                     np.broadcast_to(se, (len(elev), len(az)))], axis=-1).reshape(-1, 3)
    dirs = dirs.astype(np.float32)
    dirs_t = np.ascontiguousarray(dirs.T)
    dirs.setflags(write=False)
    dirs_t.setflags(write=False)
    return RayGrid(elev, az, dirs, dirs_t)
