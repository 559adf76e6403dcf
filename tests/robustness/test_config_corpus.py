"""Broken configuration files: one ConfigError naming the file and, where one is at fault, the
key (unknown keys by name); never a traceback."""
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datasets.camera import load_camera
from datasets.config import MAX_CONFIG_BYTES
from datasets.errors import ConfigError
from fuzz import corpus
from fuzz.targets import CONFIG_KINDS, load_config

from .conftest import failures_by_class

#: faults/scenario.py: ``type`` that is not a string (TOML array/table) -> TypeError (not ours
#: to fix; see test_fault_type_that_is_not_a_string)
KNOWN = ("fault[0].type=array", "fault[0].type=table", "fault[1].type=array",
         "fault[1].type=table")


def test_every_broken_config_is_a_config_error():
    failures, rows = failures_by_class(corpus.config_cases(per_file=8))
    unexpected = {k: [f for f in v if not any(n in f for n in KNOWN)] for k, v in failures.items()}
    assert not any(unexpected.values()), unexpected
    for cls in ("missing key", "wrong type", "out-of-range value", "unknown key",
                "not TOML / empty / nested too deep"):
        assert rows[f"config: {cls}"].tried > 0


def test_fault_type_that_is_not_a_string(tmp_path):
    from faults.scenario import load_faults

    path = tmp_path / "f.toml"
    path.write_text("[[fault]]\ntype = []\n")
    with pytest.raises(ConfigError, match=r"fault\[0\]\.type"):
        load_faults(path)


def test_unknown_key_is_named(tmp_path):
    path = tmp_path / "cam.toml"
    path.write_text("[camera]\nwidth_px = 640\nheight_px = 480\nfx_px = 500.0\nfy_px = 500.0\n"
                    "cx_px = 319.5\ncy_px = 239.5\nfocal_mm = 8\n")
    with pytest.raises(ConfigError) as e:
        load_camera(path)
    assert e.value.key == "camera.focal_mm" and "unknown key" in e.value.reason
    assert str(path) in str(e.value)


def test_deep_nesting_is_a_config_error(tmp_path):
    # was: RecursionError out of tomllib
    path = tmp_path / "deep.toml"
    path.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_camera(path)


def test_huge_file_is_refused_before_reading(tmp_path):
    path = tmp_path / "huge.toml"
    with open(path, "wb") as f:
        f.truncate(MAX_CONFIG_BYTES + 1)  # sparse: costs no disk
    with pytest.raises(ConfigError, match="too large"):
        load_camera(path)


def test_directory_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_camera(tmp_path)
    with pytest.raises(ConfigError, match="built-ins: c2land"):
        load_camera(tmp_path / "missing.toml")


@pytest.mark.parametrize("kind", CONFIG_KINDS)
@settings(suppress_health_check=[HealthCheck.too_slow])
@given(text=st.text(alphabet=st.sampled_from(list('[]{}=."\'#,\n abcxyz_0123456789-+e')),
                    max_size=120))
def test_property_arbitrary_toml_text(kind, text):
    load_config(kind, text.encode())  # raises Finding on anything but a value or ConfigError


@pytest.mark.parametrize("kind", ["camera", "scenario", "fusion", "faults"])
@settings(suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=200))
def test_property_arbitrary_bytes(kind, data):
    load_config(kind, data)
