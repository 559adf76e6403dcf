"""Simulation scenarios: TOML files (and built-ins) that set up one synthetic approach.

A scenario names a runway, an aircraft, the approach geometry, wind and turbulence, the sensors
(grades, rates, delays, outages) and the cameras. Every table and key is optional except where
noted; defaults are documented in ``docs/formats/scenario.md`` and on the option dataclasses.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic

from datasets import config
from datasets.aircraft import Aircraft, load_aircraft
from datasets.camera import Camera, CameraExtrinsics, load_camera
from datasets.errors import ConfigError
from datasets.render.options import RenderOptions, RenderOptionsError
from datasets.runway import Runway, load_runway
from datasets.sensors.baro import BaroOptions
from datasets.sensors.gnss import GnssOptions, Outage
from datasets.sensors.ils import IlsOptions
from datasets.sensors.imu import IMU_GRADES, ImuOptions
from datasets.sensors.vision import (POSE_ERROR_CORRELATED_FRACTION, POSE_ERROR_CORRELATED_TAU_S,
                                     CameraOptions)
from datasets.turbulence import Turbulence

Vec3 = tuple[float, float, float]
Finite = pydantic.confloat(allow_inf_nan=False)


class _Approach(config.Schema):
    runway: str = "septfonds"
    aircraft: str = "k50"
    start_distance_m: float = pydantic.Field(2000.0, gt=0, le=20000, allow_inf_nan=False)
    end_distance_m: float = pydantic.Field(50.0, ge=-500, le=20000, allow_inf_nan=False)
    glide_path_deg: float | None = pydantic.Field(None, ge=0.5, le=10)
    aim_distance_m: float | None = pydantic.Field(None, ge=-2000, le=5000)
    lateral_offset_m: float = pydantic.Field(0.0, ge=-2000, le=2000)
    vertical_offset_m: float = pydantic.Field(0.0, ge=-500, le=500)
    correction_time_s: float = pydantic.Field(20.0, gt=1, le=600)
    airspeed_mps: float | None = pydantic.Field(None, gt=5, lt=150)


class _Wind(config.Schema):
    north_mps: float = pydantic.Field(0.0, ge=-60, le=60)
    east_mps: float = pydantic.Field(0.0, ge=-60, le=60)
    down_mps: float = pydantic.Field(0.0, ge=-10, le=10)
    turbulence: Literal["none", "light", "moderate", "severe"] = "light"


class _Imu(config.Schema):
    grade: Literal[tuple(IMU_GRADES)] = "tactical"  # type: ignore[valid-type]
    rate_hz: float = pydantic.Field(200.0, ge=50, le=2000)


class _Outage(config.Schema):
    from_distance_m: float = pydantic.Field(allow_inf_nan=False)
    to_distance_m: float = pydantic.Field(-1e9, allow_inf_nan=False)


class _Gnss(config.Schema):
    enabled: bool = True
    rate_hz: float = pydantic.Field(5.0, ge=0.1, le=100)
    latency_ms: float = pydantic.Field(110.0, ge=0, le=2000)
    latency_jitter_ms: float = pydantic.Field(5.0, ge=0, le=500)
    sbas: bool = True
    velocity_noise_mps: float = pydantic.Field(0.05, ge=0, le=10)
    p_AinB_m: Vec3 = (0.0, 0.0, -0.3)
    outage: list[_Outage] = []


class _Baro(config.Schema):
    enabled: bool = True
    rate_hz: float = pydantic.Field(25.0, ge=0.1, le=200)
    qnh_hpa: float = pydantic.Field(1013.25, ge=870, le=1085)
    qnh_reported_hpa: float | None = pydantic.Field(None, ge=870, le=1085)
    temperature_offset_k: float = pydantic.Field(0.0, ge=-60, le=60)
    noise_pa: float = pydantic.Field(2.5, ge=0, le=1000)
    drift_pa_per_sqrt_s: float = pydantic.Field(0.3, ge=0, le=100)


class _Ils(config.Schema):
    enabled: bool = True
    rate_hz: float = pydantic.Field(10.0, ge=0.1, le=100)
    loc_noise_ddm: float = pydantic.Field(0.0008, ge=0, le=0.1)
    gs_noise_ddm: float = pydantic.Field(0.0010, ge=0, le=0.1)
    p_IinB_m: Vec3 = (0.5, 0.0, 0.0)


#: ``[render]`` / ``[camera.render]``: a preset plus any RenderOptions field (checked by
#: RenderOptions itself, so the file error names the field).
_Render = pydantic.create_model(
    "_Render",
    __base__=config.Schema,
    preset=(str | None, None),
    **{name: (Any, None)  # type: ignore[call-overload]
       for name in RenderOptions.__dataclass_fields__},
)


class _Camera(config.Schema):
    name: str | None = None
    model: str
    rate_hz: float = pydantic.Field(10.0, ge=0.1, le=100)
    exposure_ms: float = pydantic.Field(2.0, gt=0, le=100)
    processing_delay_ms: float = pydantic.Field(60.0, ge=0, le=5000)
    jitter_ms: float = pydantic.Field(10.0, ge=0, le=1000)
    pixel_sigma_px: float = pydantic.Field(0.5, gt=0, le=50)
    min_bar_width_px: float = pydantic.Field(2.0, ge=0, le=100)
    min_bar_length_px: float = pydantic.Field(5.0, ge=0, le=100)
    max_range_m: float = pydantic.Field(3000.0, gt=0)
    correlated_fraction: (Annotated[float, pydantic.Field(ge=0, lt=1, allow_inf_nan=False)]
                          | Annotated[list[Annotated[float, pydantic.Field(ge=0, lt=1, allow_inf_nan=False)]],
                                      pydantic.Field(min_length=6, max_length=6)]) = list(POSE_ERROR_CORRELATED_FRACTION)
    correlated_tau_s: float = pydantic.Field(POSE_ERROR_CORRELATED_TAU_S, gt=0, le=1e6, allow_inf_nan=False)
    R_BtoC_rpy_deg: Vec3 | None = None
    p_CinB_m: Vec3 | None = None
    render: _Render | None = None  # type: ignore[valid-type]


class _Scenario(config.Schema):
    name: str = ""
    description: str = ""
    seed: int = pydantic.Field(0, ge=0, lt=2**63)
    noise: bool = True
    approach: _Approach = _Approach()
    wind: _Wind = _Wind()
    imu: _Imu = _Imu()
    gnss: _Gnss = _Gnss()
    baro: _Baro = _Baro()
    ils: _Ils = _Ils()
    camera: list[_Camera] = []
    render: _Render | None = None  # type: ignore[valid-type]


def _render_options(source: str, key: str, top: Any, own: Any) -> RenderOptions:
    """RenderOptions of one camera: its ``[camera.render]`` keys over the top-level ``[render]``
    keys, applied to the preset named there (default ``"default"``)."""
    merged: dict[str, Any] = {}
    for table in (top, own):
        if table is not None:
            merged |= {k: v for k, v in table.model_dump().items() if v is not None}
    preset = merged.pop("preset", "default")
    where = key if own is not None and own.model_dump().get("preset") is not None else "render"
    try:
        return RenderOptions.preset(preset, **merged)
    except RenderOptionsError as exc:
        if exc.field == "preset":
            raise ConfigError(source, f"{where}.preset", exc.reason) from None
        owner = key if own is not None and own.model_dump().get(exc.field) is not None else "render"
        raise ConfigError(source, f"{owner}.{exc.field}", exc.reason) from None


@dataclass(frozen=True)
class Scenario:
    """A fully resolved scenario (all referenced models loaded). See ``docs/formats/scenario.md``.

    Attributes mirror the file: ``runway``, ``aircraft``, approach geometry, ``wind_inN_mps``,
    ``turbulence``, the sensor option dataclasses (``None`` for a sensor switched off) and the
    cameras. ``source`` is where it was loaded from.
    """

    name: str
    description: str
    source: str
    seed: int
    noise: bool
    runway: Runway
    aircraft: Aircraft
    start_distance_m: float
    end_distance_m: float
    glide_path_deg: float
    aim_z_m: float
    lateral_offset_m: float
    vertical_offset_m: float
    correction_time_s: float
    airspeed_mps: float
    wind_inN_mps: Vec3
    turbulence: Turbulence
    imu: ImuOptions
    imu_rate_hz: float
    gnss: GnssOptions | None
    baro: BaroOptions | None
    ils: IlsOptions | None
    cameras: tuple[CameraOptions, ...] = field(default_factory=tuple)
    #: image-renderer options of each camera (same order as ``cameras``), from ``[render]`` and
    #: ``[camera.render]``
    render: tuple[RenderOptions, ...] = field(default_factory=tuple)

    def with_seed(self, seed: int) -> "Scenario":
        from dataclasses import replace
        return replace(self, seed=int(seed))

    def summary(self) -> dict[str, Any]:
        return {
            "scenario": self.name, "runway": self.runway.name, "aircraft": self.aircraft.name,
            "start_distance_m": self.start_distance_m, "end_distance_m": self.end_distance_m,
            "glide_path_deg": self.glide_path_deg, "seed": self.seed, "noise": self.noise,
            "cameras": [c.camera.name for c in self.cameras],
        }


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario name or a scenario TOML file, with every model it names loaded.

    Runway, aircraft and camera references are built-in names or paths relative to the file.
    """
    source, s = config.load("scenario", _Scenario, name_or_path)
    base = Path(str(name_or_path)).parent if Path(str(name_or_path)).is_file() else None

    def ref(value: str) -> str:
        if base is not None and not Path(value).is_absolute() and (base / value).is_file():
            return str(base / value)
        return value

    def sub(key: str, fn, value: str):
        try:
            return fn(ref(value))
        except ConfigError as exc:
            raise ConfigError(source, key, f"{value!r}: {exc}") from None

    runway = sub("approach.runway", load_runway, s.approach.runway)
    aircraft = sub("approach.aircraft", load_aircraft, s.approach.aircraft)
    ils_geom = runway.ils
    glide = s.approach.glide_path_deg or (ils_geom.glide_path_deg if ils_geom else 3.0)
    if s.approach.aim_distance_m is not None:
        aim_z = s.approach.aim_distance_m - runway.marker_setback_m
    elif ils_geom is not None:
        aim_z = ils_geom.gs_setback_m - runway.marker_setback_m
    else:
        aim_z = 300.0 - runway.marker_setback_m
    if s.approach.start_distance_m <= s.approach.end_distance_m:
        raise ConfigError(source, "approach.start_distance_m", "must exceed end_distance_m")
    cams: list[CameraOptions] = []
    render_opts: list[RenderOptions] = []
    names: set[str] = set()
    for i, c in enumerate(s.camera):
        key = f"camera[{i}]"
        cam: Camera = sub(f"{key}.model", load_camera, c.model)
        if c.R_BtoC_rpy_deg is not None or c.p_CinB_m is not None:
            ext = cam.extrinsics
            rpy = c.R_BtoC_rpy_deg if c.R_BtoC_rpy_deg is not None else ext.mount_deg
            lever = c.p_CinB_m if c.p_CinB_m is not None else tuple(ext.p_CinB_m)
            cam = cam.with_extrinsics(CameraExtrinsics.from_mount_deg(*rpy, p_CinB_m=lever))
        if c.name:
            cam = Camera(c.name, cam.intrinsics, cam.extrinsics)
        if cam.name in names:
            raise ConfigError(source, f"{key}.name", f"duplicate camera name {cam.name!r}")
        names.add(cam.name)
        opts = c.model_dump(exclude={"name", "model", "R_BtoC_rpy_deg", "p_CinB_m", "render"})
        cams.append(CameraOptions(camera=cam, **opts))
        render_opts.append(_render_options(source, f"{key}.render", s.render, c.render))
    for i, o in enumerate(s.gnss.outage):
        if o.from_distance_m < o.to_distance_m:
            raise ConfigError(source, f"gnss.outage[{i}]", "from_distance_m must be >= to_distance_m")
    g = s.gnss
    gnss = None if not g.enabled else GnssOptions(
        rate_hz=g.rate_hz, latency_ms=g.latency_ms, latency_jitter_ms=g.latency_jitter_ms,
        sbas=g.sbas, velocity_noise_mps=g.velocity_noise_mps, p_AinB_m=tuple(g.p_AinB_m),
        outages=tuple(Outage(o.from_distance_m, o.to_distance_m) for o in g.outage),
    )
    b = s.baro
    baro = None if not b.enabled else BaroOptions(
        rate_hz=b.rate_hz, qnh_hpa=b.qnh_hpa,
        qnh_reported_hpa=b.qnh_reported_hpa if b.qnh_reported_hpa is not None else b.qnh_hpa + 0.4,
        temperature_offset_k=b.temperature_offset_k, noise_pa=b.noise_pa,
        drift_pa_per_sqrt_s=b.drift_pa_per_sqrt_s,
    )
    il = s.ils
    ils = None if not (il.enabled and ils_geom is not None) else IlsOptions(
        rate_hz=il.rate_hz, loc_noise_ddm=il.loc_noise_ddm, gs_noise_ddm=il.gs_noise_ddm,
        p_IinB_m=tuple(il.p_IinB_m),
    )
    return Scenario(
        name=s.name or Path(str(name_or_path)).stem, description=s.description, source=source,
        seed=s.seed, noise=s.noise, runway=runway, aircraft=aircraft,
        start_distance_m=s.approach.start_distance_m, end_distance_m=s.approach.end_distance_m,
        glide_path_deg=float(glide), aim_z_m=float(aim_z),
        lateral_offset_m=s.approach.lateral_offset_m, vertical_offset_m=s.approach.vertical_offset_m,
        correction_time_s=s.approach.correction_time_s,
        airspeed_mps=s.approach.airspeed_mps or aircraft.approach_airspeed_mps,
        wind_inN_mps=(s.wind.north_mps, s.wind.east_mps, s.wind.down_mps),
        turbulence=Turbulence(s.wind.turbulence), imu=ImuOptions(grade=s.imu.grade),
        imu_rate_hz=s.imu.rate_hz, gnss=gnss, baro=baro, ils=ils, cameras=tuple(cams),
        render=tuple(render_opts),
    )
