"""The runwaynav command line, end to end (in-process and as a subprocess)."""
import json
import subprocess
import sys

import pytest

from runwaynav.cli import main


def test_demo_runs_the_whole_chain(tmp_path, capsys):
    # a shortened approach so the test stays quick; `runwaynav demo` itself flies from 2 km
    sc = tmp_path / "short.toml"
    sc.write_text("[approach]\nstart_distance_m = 450\n[[camera]]\nname = 'wide'\n"
                  "model = 'sztaki-wide'\nR_BtoC_rpy_deg = [0, -10, 0]\n")
    assert main(["demo", "--scenario", str(sc), "--out", str(tmp_path), "--image-every", "5",
                 "--vision-range-m", "400"]) == 0
    out = capsys.readouterr().out
    assert "detector:" in out and "fused state" in out and "GnssFix" in out
    assert (tmp_path / "demo.mcap").stat().st_size > 100_000
    summary = json.loads((tmp_path / "demo-summary.json").read_text())
    assert summary["measurements"]["vision"]["fused"] > 5
    assert any(b["samples"] for b in summary["bins"])


def test_simulate_then_inspect(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text("[approach]\nstart_distance_m = 400\n[[camera]]\nmodel = 'sztaki-wide'\n"
                 "R_BtoC_rpy_deg = [0, -10, 0]\n")
    out = tmp_path / "run.mcap"
    assert main(["simulate", "--scenario", str(f), "--seed", "5", "--out", str(out)]) == 0
    assert out.exists()
    capsys.readouterr()
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ImuSample" in text


@pytest.mark.parametrize("argv, words", [
    (["simulate", "--scenario", "nope", "--out", "x.mcap"], "nope"),
    (["simulate", "--scenario", "septfonds-wide", "--seed", "-1", "--out", "x.mcap"], "seed"),
    (["inspect", "missing.mcap"], "missing.mcap"),
])
def test_user_errors_are_one_line_messages(argv, words, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "runwaynav: error:" in err and words in err and "Traceback" not in err


def test_bad_scenario_file_names_key(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text("[wind]\nturbulence = 'hurricane'\n")
    assert main(["simulate", "--scenario", str(f), "--out", str(tmp_path / "o.mcap")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "wind.turbulence" in err


def test_list_shows_builtins(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("septfonds-gnss-loss", "loan09-c2land", "sztaki-narrow", "k50", "septfonds",
                 "gnss-step", "ils-beam-bends", "nominal", "gnss-failure"):
        assert name in out


def test_console_script_entry_point(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "runwaynav.cli", "list"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and "scenarios" in proc.stdout


def test_replay_of_a_truncated_log_keeps_what_could_be_read(tmp_path, capsys):
    sc = tmp_path / "s.toml"
    sc.write_text("[approach]\nstart_distance_m = 300\n[[camera]]\nmodel = 'sztaki-wide'\n"
                  "R_BtoC_rpy_deg = [0, -10, 0]\n")
    full = tmp_path / "run.mcap"
    assert main(["simulate", "--scenario", str(sc), "--out", str(full)]) == 0
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    capsys.readouterr()
    assert main(["replay", str(cut), "--out", str(tmp_path / "r.mcap"),
                 "--json", str(tmp_path / "r.json")]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "records read before the damage" in err
    summary = json.loads((tmp_path / "r.json").read_text())
    assert summary["measurements"]["gnss"]["fused"] > 10
