"""Fault scenario files: ``[[fault]]`` tables, each a fault type, its window and magnitudes.

```toml
[[fault]]
type = "gnss.step"            # a key of faults.models.FAULT_TYPES
from_distance_m = 600.0       # window: distance to the threshold ...
start_s = 10.0                # ... and/or seconds since the start of the run
offset_inN_m = [0.0, 15.0, 0.0]
seed = 3
```

Unknown types or keys, wrong types and bad values raise ``ConfigError`` naming the file and the
key (``fault[1].rate_inN_mps``).

**Fault scenario files** (:func:`load_fault_scenario`, built-ins in
``faults/builtin/scenario/``) combine an approach, its faults and the filter settings: a
simulation scenario (read by ``datasets.scenario``, which knows nothing of faults) plus
``[[fault]]`` tables, a ``[fusion]`` and an ``[integrity]`` table, and optionally
``base = "<simulation scenario>"`` to start from::

    name = "gnss-ramp"
    base = "septfonds-wide"
    [approach]
    start_distance_m = 900.0
    [[fault]]
    type = "gnss.ramp"
    from_distance_m = 600.0
    [integrity]
    operation = "lpv-200"

The approach part goes to ``datasets.scenario.load_scenario`` through a temporary file (its
relative runway / aircraft / camera references made absolute first), ``[fusion]`` to
``fusion.options.load_fusion_options``, ``[integrity]`` to
``fusion.integrity.load_integrity_options``; every error names this file and the full key.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import re
import tempfile
import tomllib
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import tomli_w

from datasets import config
from datasets.errors import ConfigError
from datasets.scenario import Scenario, load_scenario
from faults.models import FAULT_TYPES, Fault, Window

if typing.TYPE_CHECKING:  # imported where used: ``import faults`` stays free of GTSAM
    from fusion.integrity import IntegrityOptions
    from fusion.options import FusionOptions

_WINDOW_KEYS = ("start_s", "end_s", "from_distance_m", "to_distance_m")


def _coerce(source: str, key: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, key, f"must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, key, f"must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(source, key, f"must be a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(source, key, f"must be a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list) or len(value) != len(args):
            raise ConfigError(source, key, f"must be a list of {len(args)} numbers, got {value!r}")
        return tuple(_coerce(source, f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args)))
    raise ConfigError(source, key, f"unsupported type {hint}")  # pragma: no cover


def faults_from_tables(source: str, tables: Any, prefix: str = "fault") -> list[Fault]:
    """Build faults from parsed ``[[fault]]`` tables."""
    if not isinstance(tables, list):
        raise ConfigError(source, prefix, "must be an array of tables ([[fault]])")
    out: list[Fault] = []
    for i, table in enumerate(tables):
        key = f"{prefix}[{i}]"
        if not isinstance(table, dict):
            raise ConfigError(source, key, "must be a table")
        kind = table.get("type")
        if not isinstance(kind, str) or kind not in FAULT_TYPES:
            raise ConfigError(source, f"{key}.type",
                              f"unknown fault type {kind!r} (known: {', '.join(sorted(FAULT_TYPES))})")
        cls = FAULT_TYPES[kind]
        hints = typing.get_type_hints(cls)
        fields = {f.name for f in dataclasses.fields(cls)} - {"window"}
        window_args: dict[str, float] = {}
        args: dict[str, Any] = {}
        for name, value in table.items():
            if name == "type":
                continue
            if name in _WINDOW_KEYS:
                window_args[name] = _coerce(source, f"{key}.{name}", value, float)
            elif name in fields:
                args[name] = _coerce(source, f"{key}.{name}", value, hints[name])
            else:
                raise ConfigError(source, f"{key}.{name}", f"unknown key for {kind}")
        try:
            window = Window(**window_args)
        except ValueError as exc:
            raise ConfigError(source, key, str(exc)) from None
        fault = cls(window=window, **args)
        _check(source, key, fault)
        out.append(fault)
    return out


def _check(source: str, key: str, fault: Fault) -> None:
    """Magnitudes that make no sense are errors now, not surprises in the middle of a run."""
    for name in ("probability",):
        v = getattr(fault, name, None)
        if v is not None and not 0.0 <= v <= 1.0:
            raise ConfigError(source, f"{key}.{name}", f"must be within [0, 1], got {v}")
    for name in ("sigma_m", "velocity_sigma_mps", "delay_ms", "jitter_ms", "lag_ms", "ramp_s",
                 "max_sigma_m", "max_offset_m", "sigma_h_m", "sigma_v_m", "tau_s", "wavelength_m",
                 "loc_sigma_ddm", "gs_sigma_ddm", "offset_m"):
        v = getattr(fault, name, None)
        if v is not None and v < 0:
            raise ConfigError(source, f"{key}.{name}", f"must be >= 0, got {v}")
    for name in ("tau_s", "wavelength_m", "ramp_s"):
        v = getattr(fault, name, None)
        if v is not None and v == 0:
            raise ConfigError(source, f"{key}.{name}", "must be > 0")
    sensor = getattr(fault, "sensor", None)
    from faults.models import SENSORS
    if sensor is not None and sensor not in SENSORS:
        raise ConfigError(source, f"{key}.sensor", f"unknown sensor {sensor!r} (known: {', '.join(SENSORS)})")
    if getattr(fault, "keep_every", 1) < 1:
        raise ConfigError(source, f"{key}.keep_every", "must be >= 1")
    beam = getattr(fault, "beam", None)
    if beam is not None and beam not in ("localizer", "glideslope"):
        raise ConfigError(source, f"{key}.beam", "must be 'localizer' or 'glideslope'")


def load_faults(name_or_path: str | Path) -> list[Fault]:
    """The faults of a TOML file (a fault-scenario built-in name or a path)."""
    source, table = config.resolve("faults", name_or_path)
    unknown = set(table) - {"fault", "name", "description"}
    if unknown:
        raise ConfigError(source, sorted(unknown)[0], "unknown key (a fault file has [[fault]] tables)")
    return faults_from_tables(source, table.get("fault", []))


# --- fault scenario files: an approach, its faults and the filter settings -------------------------
#: the tables of a fault-scenario file that are not the simulation scenario's
_FAULT_SCENARIO_TABLES = ("base", "fault", "fusion", "integrity")
#: keys of a simulation scenario that name other files (resolved relative to their own file)
_REF_KEYS = (("approach", "runway"), ("approach", "aircraft"))
_KEY_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def builtin_names(kind: str) -> list[str]:
    """Names of the built-ins of ``faults/builtin/<kind>/`` (``scenario``, ``campaign``)."""
    folder = resources.files("faults") / "builtin" / kind
    if not folder.is_dir():
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def resolve(kind: str, name_or_path: str | Path) -> tuple[str, dict[str, Any], Path | None]:
    """A built-in of ``faults/builtin/<kind>/`` by name, else a TOML file.

    Returns ``(source label, parsed table, folder of the file or None for a built-in)``.

    Raises:
        ConfigError: unknown name, unreadable file or invalid TOML.
    """
    text = str(name_or_path)
    if text in builtin_names(kind):
        label = f"built-in {kind} '{text}'"
        body = (resources.files("faults") / "builtin" / kind / f"{text}.toml").read_text()
        try:
            return label, tomllib.loads(body), None
        except tomllib.TOMLDecodeError as exc:  # pragma: no cover - built-ins are tested
            raise ConfigError(label, "", f"invalid TOML: {exc}") from None
    if not Path(text).is_file():
        known = ", ".join(builtin_names(kind)) or "none"
        raise ConfigError(text, "", f"no such file, and not a built-in fault {kind} "
                                    f"(built-ins: {known})")
    source, table = config.resolve("", text)
    return source, table, Path(text).resolve().parent


def _split_key(source: str, dotted: str) -> list[str | int]:
    """``"fault[0].rate_inN_mps"`` -> ``["fault", 0, "rate_inN_mps"]``."""
    parts: list[str | int] = []
    for token in dotted.split("."):
        m = _KEY_PART.match(token)
        if m is None:
            raise ConfigError(source, dotted, "not a key path (use e.g. approach.start_distance_m "
                                              "or fault[0].rate_inN_mps)")
        parts.append(m.group(1))
        parts.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return parts


def set_key(source: str, table: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``dotted`` (``approach.start_distance_m``, ``fault[0].rate_inN_mps``) in a parsed
    table in place; missing tables are created, list indices must exist."""
    parts = _split_key(source, dotted)
    node: Any = table
    for here, nxt in zip(parts[:-1], parts[1:]):
        if isinstance(here, int):
            if not isinstance(node, list) or here >= len(node):
                raise ConfigError(source, dotted, f"index [{here}] does not exist in the scenario")
            node = node[here]
            continue
        if not isinstance(node, dict):
            raise ConfigError(source, dotted, f"{here!r} is not inside a table")
        if here not in node:
            if isinstance(nxt, int):
                raise ConfigError(source, dotted, f"the scenario has no {here!r} array")
            node[here] = {}
        node = node[here]
    last = parts[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last >= len(node):
            raise ConfigError(source, dotted, f"index [{last}] does not exist in the scenario")
        node[last] = value
    elif not isinstance(node, dict):
        raise ConfigError(source, dotted, "the parent is not a table")
    else:
        node[last] = value


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``: tables merge key by key, anything else (arrays of tables
    included) is replaced."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        both = isinstance(v, dict) and isinstance(out.get(k), dict)
        out[k] = _merge(out[k], v) if both else copy.deepcopy(v)
    return out


def _absolute_refs(table: dict[str, Any], folder: Path | None) -> dict[str, Any]:
    """Runway, aircraft and camera references relative to ``folder`` made absolute, so the
    table means the same wherever it is written."""
    if folder is None:
        return table
    out = copy.deepcopy(table)

    def fix(holder: Any, key: str) -> None:
        if isinstance(holder, dict) and isinstance(holder.get(key), str):
            ref = Path(holder[key])
            if not ref.is_absolute() and (folder / ref).is_file():
                holder[key] = str(folder / ref)

    for tab, key in _REF_KEYS:
        fix(out.get(tab), key)
    for cam in out.get("camera", []) if isinstance(out.get("camera"), list) else []:
        fix(cam, "model")
    return out


@dataclass(frozen=True)
class FaultScenario:
    """A fault scenario file resolved: the approach, its faults and the filter settings.

    Attributes:
        name, description: from the file (the name defaults to the file's stem).
        source: where it was loaded from.
        scenario: the simulation scenario (``datasets.scenario.Scenario``).
        faults: the ``[[fault]]`` tables, in order.
        fusion: ``[fusion]`` as :class:`fusion.options.FusionOptions` (defaults when absent).
        integrity: ``[integrity]`` as :class:`fusion.integrity.IntegrityOptions` (defaults when
            absent).
        table: the merged table the scenario was built from (base, file and overrides).
    """

    name: str
    description: str
    source: str
    scenario: Scenario
    faults: tuple[Fault, ...]
    fusion: FusionOptions
    integrity: IntegrityOptions
    table: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)


def _via_file(source: str, prefix: str, table: dict[str, Any], loader: Callable[[Path], Any]) -> Any:
    """Run a file loader of a lower layer on a table: written to a temporary TOML file, errors
    renamed to the real source and key path."""
    with tempfile.TemporaryDirectory(prefix="runwaynav-") as tmp:
        path = Path(tmp) / f"{prefix or 'scenario'}.toml"
        try:
            path.write_text(tomli_w.dumps(table))
        except (TypeError, ValueError) as exc:  # e.g. an override of None from Python
            raise ConfigError(source, prefix, f"a value is not representable in TOML: {exc}") from None
        try:
            return loader(path)
        except ConfigError as exc:
            key = ".".join(p for p in (prefix, exc.key) if p)
            raise ConfigError(source, key, exc.reason.replace(str(path), source)) from None


def load_fault_scenario(name_or_path: str | Path,
                        overrides: Mapping[str, Any] | None = None) -> FaultScenario:
    """A fault scenario: a built-in name (``faults/builtin/scenario/``) or a TOML file.

    The file is a simulation scenario (``docs/formats/scenario.md``; ``datasets.scenario``
    reads that part) plus ``[[fault]]`` tables, a ``[fusion]`` table (the keys of a fusion
    options file) and an ``[integrity]`` table. ``base = "septfonds-wide"`` starts from a
    simulation scenario (built-in or path) and merges the file's tables over it. ``overrides``
    (dotted key -> value, as campaign sweeps give) are set last.

    Raises:
        ConfigError: naming the file and the key, for any problem in any part.
    """
    source, table, folder = resolve("scenario", name_or_path)
    table = _absolute_refs(table, folder)
    base = table.get("base")
    if base is not None:
        if not isinstance(base, str):
            raise ConfigError(source, "base", f"must be a scenario name or path, got {base!r}")
        ref = str(folder / base) if folder is not None and (folder / base).is_file() else base
        try:
            base_source, base_table = config.resolve("scenario", ref)
        except ConfigError as exc:
            raise ConfigError(source, "base", f"{base!r}: {exc}") from None
        base_folder = Path(ref).resolve().parent if Path(ref).is_file() else None
        table = _merge(_absolute_refs(base_table, base_folder), table)
    default_name = Path(str(name_or_path)).stem
    table.setdefault("name", default_name)
    for key, value in (overrides or {}).items():
        set_key(source, table, key, copy.deepcopy(value))
    approach = {k: v for k, v in table.items() if k not in _FAULT_SCENARIO_TABLES}
    for key in ("fusion", "integrity"):
        if not isinstance(table.get(key, {}), dict):
            raise ConfigError(source, key, "must be a table")
    scenario = _via_file(source, "", approach, load_scenario)
    scenario = dataclasses.replace(scenario, source=source)
    faults = tuple(faults_from_tables(source, table.get("fault", [])))
    from fusion.options import FusionOptions, load_fusion_options

    fusion_table = table.get("fusion", {})
    fusion = (_via_file(source, "fusion", fusion_table, load_fusion_options) if fusion_table
              else FusionOptions())
    integrity = _integrity_options(source, table.get("integrity", {}))
    return FaultScenario(name=str(table["name"]), description=str(table.get("description", "")),
                         source=source, scenario=scenario, faults=faults, fusion=fusion,
                         integrity=integrity, table=table)


def _integrity_options(source: str, table: dict[str, Any]) -> IntegrityOptions:
    from fusion.integrity import load_integrity_options

    try:
        return load_integrity_options(table)
    except ConfigError as exc:
        raise ConfigError(source, ".".join(p for p in ("integrity", exc.key) if p), exc.reason) from None
