"""The command line on bad input: a last line ``runwaynav: error: <input>: <what>`` and exit
status 2 (or a warning and the data that could be read), never a traceback."""
import subprocess
import sys

import pytest

from fuzz import builders
from runwaynav.cli import main


def _bad_files(tmp_path):
    files = {
        "empty.mcap": b"",
        "text.mcap": b"hello\n",
        "cut.tlog": builders.built_tlog()[:5],
        "garbage.bin": b"\xa3\x95" + bytes(300),
        "png.tlog": b"\x89PNG\r\n\x1a\n" + bytes(100),
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    return files


@pytest.mark.parametrize("name", ["empty.mcap", "text.mcap", "cut.tlog", "garbage.bin",
                                  "png.tlog"])
def test_replay_of_unusable_logs_is_one_line(tmp_path, capsys, name):
    _bad_files(tmp_path)
    status = main(["replay", str(tmp_path / name), "--out", str(tmp_path / "out.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and "Traceback" not in "\n".join(err)
    assert err[-1].startswith("runwaynav: error: ") and name in err[-1]
    assert all(line.startswith("runwaynav: ") for line in err)  # warnings, then the error


def test_inspect_of_damaged_logs(tmp_path, capsys):
    _bad_files(tmp_path)
    cut = tmp_path / "cut.mcap"
    data = builders.mcap_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert main(["inspect", str(cut)]) == 1  # read as far as possible, problem said
    out = capsys.readouterr()
    assert "Traceback" not in out.err and "cut.mcap" in out.out + out.err
    assert main(["inspect", str(tmp_path / "empty.mcap")]) == 2
    assert "empty file" in capsys.readouterr().err


def test_replay_of_a_truncated_log_keeps_what_was_read(tmp_path, capsys):
    from fuzz.targets import approach

    from datasets.logs import McapLogWriter

    recs, _, meta = approach()
    full = tmp_path / "full.mcap"
    with McapLogWriter(full, {k: str(v) for k, v in meta.items()}, chunk_size=8192) as w:
        w.write_many(recs)  # small chunks: a cut loses only the last one
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    status = main(["replay", str(cut), "--out", str(tmp_path / "out.mcap")])
    captured = capsys.readouterr()
    assert status == 0
    assert "warning" in captured.err and "records read before the damage" in captured.err
    assert (tmp_path / "out.mcap").stat().st_size > 0


@pytest.mark.parametrize("args, words", [
    (["simulate", "--scenario", "no-such-scenario", "--out", "x.mcap"], "no-such-scenario"),
    (["detect", "--camera", "nope.toml", "--marker", "loan09", "a.png"], "nope.toml"),
])
def test_bad_configuration_names(tmp_path, capsys, args, words):
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("runwaynav: error: ") and words in err[0]


def test_bad_fusion_config_names_file_and_key(tmp_path, capsys):
    cfg = tmp_path / "fusion.toml"
    cfg.write_text("lag_s = -1\n")
    (tmp_path / "x.mcap").write_bytes(builders.mcap_bytes())
    assert main(["replay", str(tmp_path / "x.mcap"), "--out", str(tmp_path / "o.mcap"),
                 "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "fusion.toml" in err and "lag_s" in err


def test_a_real_process_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\xa3\x95\x80" + bytes(500))
    proc = subprocess.run([sys.executable, "-m", "runwaynav.cli", "inspect", str(bad)],
                          capture_output=True, text=True, timeout=120)
    assert "Traceback" not in proc.stderr and proc.returncode == 0
    assert "warning: " in proc.stdout and "FMT" in proc.stdout  # the damage is reported
