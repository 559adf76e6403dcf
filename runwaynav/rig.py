"""What a log or a live link is flown against: the runway (frames N and R) and the cameras.

One place decides it, for ``replay``, ``analyze`` and ``live``:

1. ``--runway`` / ``--camera`` given on the command line win;
2. else the scenario named in the metadata (a log from ``runwaynav simulate``), when it loads and
   names the same runway;
3. else the runway named in the metadata, with the built-in camera models of its ``camera_*``
   entries;
4. else (a MAVLink log of a flight that knows no runway) a stand-in
   :func:`datasets.runway.site_runway` at the first 3-D GNSS fix: the local frame is anchored
   there and nothing runway-specific (ILS, vision) can be fused. Its elevation is the fix's
   height; with the metadata's ``gnss_geoid_undulation_m`` (the fix heights are then
   ellipsoidal) the elevation is AMSL and the undulation is the runway's, so the barometric
   reference of the log (``baro_qnh_reference_hpa``, at the same fix) puts the site at 0 m.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from datasets.camera import Camera, load_camera
from datasets.errors import ConfigError, RunwaynavError
from datasets.records import GnssFix, GnssFixType
from datasets.runway import Runway, load_runway, site_runway
from datasets.scenario import load_scenario


@dataclass(frozen=True)
class Rig:
    """The runway, the cameras by name, and how they were chosen (``note``, for reports).

    ``site`` is True for the stand-in runway of case 4 above.
    """

    runway: Runway
    cameras: dict[str, Camera] = field(default_factory=dict)
    note: str = ""
    site: bool = False


def _from_scenario(metadata: Mapping[str, str]) -> Rig | None:
    source = metadata.get("scenario_source", "")
    name = metadata.get("scenario", "")
    for ref in (source.removeprefix("built-in scenario '").removesuffix("'"), name):
        if not ref:
            continue
        try:
            sc = load_scenario(ref)
        except RunwaynavError:
            continue
        if sc.runway.name == metadata.get("runway", sc.runway.name):
            return Rig(sc.runway, {c.camera.name: c.camera for c in sc.cameras}, f"scenario {ref!r}")
    return None


def _metadata_cameras(metadata: Mapping[str, str]) -> dict[str, Camera]:
    cams = {}
    for key, model in metadata.items():
        if key.startswith("camera_"):
            try:
                cams[key[len("camera_"):]] = load_camera(model)
            except RunwaynavError:
                pass
    return cams


def first_3d_fix(records: Iterable[Any]) -> GnssFix | None:
    """The first GNSS fix of type 3-D or better, or None."""
    for r in records:
        if isinstance(r, GnssFix) and r.fix_type >= GnssFixType.FIX_3D:
            return r
    return None


def rig_for_log(metadata: Mapping[str, str], records: Iterable[Any] = (), runway: str | None = None,
                cameras: Mapping[str, str] | None = None) -> Rig:
    """Choose the runway and cameras for a log (see the module docstring for the order).

    Args:
        metadata: the log's metadata.
        records: the log's records (only searched for the first 3-D GNSS fix in case 4).
        runway: a runway name or TOML file given by the user, or None.
        cameras: camera name -> model name or TOML file given by the user, or None.

    Raises:
        ConfigError: a given runway/camera does not load, or nothing anchors the local frame
            (no runway named anywhere and no 3-D GNSS fix).
    """
    given_cams = {name: load_camera(ref) for name, ref in (cameras or {}).items()}
    if runway is not None:
        rw = load_runway(runway)
        cams = given_cams or _metadata_cameras(metadata)
        return Rig(rw, cams, f"runway {runway!r} given")
    rig = _from_scenario(metadata)
    if rig is not None:
        return Rig(rig.runway, given_cams or rig.cameras, rig.note)
    name = metadata.get("runway")
    if name:
        note = "runway and built-in camera models (extrinsics may differ)"
        return Rig(load_runway(name), given_cams or _metadata_cameras(metadata), note)
    fix = first_3d_fix(records)
    if fix is None:
        raise ConfigError("log", "runway", "the log names no runway and has no 3-D GNSS fix to "
                          "anchor a local frame; give --runway NAME|FILE")
    t_s = fix.t_ns / 1e9
    note = (f"no runway: local frame at the first 3-D GNSS fix ({fix.lat_deg:.7f}, "
            f"{fix.lon_deg:.7f}, {fix.height_m:.1f} m) at t = {t_s:.3f} s; ILS and vision not fused")
    site = site_runway(fix.lat_deg, fix.lon_deg, fix.height_m)
    try:
        und = float(metadata.get("gnss_geoid_undulation_m", "nan"))
    except ValueError:
        und = math.nan
    if math.isfinite(und) and abs(und) < 200.0:
        site = replace(site, elevation_m=fix.height_m - und, geoid_undulation_m=und)
    return Rig(site, given_cams, note, site=True)
