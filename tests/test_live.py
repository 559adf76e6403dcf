"""``runwaynav live`` with real peers on loopback: a sender process streaming a tlog over UDP,
MAVProxy as a router, signing, an impaired link, a sender that reboots, a link that drops.

The telemetry is a simulated approach written as MAVLink (``records_to_tlog``: HIGHRES_IMU at
200 Hz, GPS_INPUT at 5 Hz, SCALED_PRESSURE at 25 Hz), because the shared real tlog has no 3-D
fix and a 1.25 Hz IMU; the real tlog is streamed too, to prove the link and decoder path on
real traffic. Every process started here is killed by its id at the end of its test.
"""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from datasets.errors import ConfigError
from runwaynav.mavlink_out import (
    Impairments, OutputOptions, Packer, odometry_covariances, play_tlog, read_tlog_packets,
    records_to_tlog, udp_sender,
)

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
FSBATT = ROOT.parent / "shared" / "data" / "flightlogs" / "dronekit_la_testdata_fs-batt.tlog"
needs_fsbatt = pytest.mark.skipif(not FSBATT.is_file() and not os.environ.get("CI"),
                                  reason="shared flight logs not present")
KEY = bytes(range(1, 33))


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kill(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)


class Live:
    """``runwaynav live`` in its own process, writing into ``tmp``."""

    def __init__(self, tmp, port, *extra, name="live"):
        self.out = tmp / f"{name}.mcap"
        self.json = tmp / f"{name}.json"
        self.err = tmp / f"{name}.err"
        self.prefix = tmp / name
        cmd = [PY, "-m", "runwaynav.cli", "live", f"udpin:127.0.0.1:{port}", "--out", str(self.out),
               "--json", str(self.json), "--duration-s", "90", *extra]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=open(self.err, "w"),
                                     start_new_session=True, text=True)
        deadline = time.monotonic() + 60
        while "live: listening" not in self.err.read_text():
            assert self.proc.poll() is None, self.err.read_text()
            assert time.monotonic() < deadline, "live did not start"
            time.sleep(0.05)

    def wait(self, timeout=60):
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        finally:
            _kill(self.proc)
        assert self.proc.returncode == 0, self.err.read_text()
        self.stdout = out
        return json.loads(self.json.read_text())


def _play(tlog, port, *extra, timeout=60):
    r = subprocess.run([PY, "-m", "runwaynav.mavlink_out", str(tlog), f"127.0.0.1:{port}", *extra],
                       cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout + r.stderr
    return dict(kv.split("=") for kv in r.stdout.split())


def _states(path, topic="/fusion/state"):
    from mcap.reader import make_reader

    out = {}
    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=[topic]):
            d = json.loads(msg.data)
            out[d["t_ns"]] = d
    return out


def _vec(d):
    return np.array(d["p_BinN_m"] + d["v_BinN_mps"] + d["q_BtoN_wxyz"], float)


def _sent(path):
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), notimestamps=False)
    msgs = []
    while True:
        m = conn.recv_match()
        if m is None:
            break
        msgs.append(m)
    conn.close()
    return msgs


@pytest.fixture(scope="module")
def approach(tmp_path_factory):
    """A 12 s simulated approach as a tlog, its truth, and `runwaynav replay` of the tlog."""
    from datasets.scenario import load_scenario
    from datasets.simulator import simulate
    from runwaynav.cli import main

    tmp = tmp_path_factory.mktemp("approach")
    sc = load_scenario("septfonds-wide")
    sc = replace(sc, start_distance_m=330.0, cameras=(), ils=None,
                 gnss=replace(sc.gnss, latency_ms=0.0, latency_jitter_ms=0.0))
    result = simulate(sc)
    tlog = tmp / "approach.tlog"
    counts = records_to_tlog(result.records, tlog)
    assert counts["HIGHRES_IMU"] > 2000 and counts["GPS_INPUT"] > 50
    # the same options for both: replay of a recorded log without --config takes a post-flight
    # profile (0.5 s smoother updates), live never does
    config = tmp / "fusion.toml"
    config.write_text("update_period_s = 0.1  # the default, said explicitly\n")
    assert main(["replay", str(tlog), "--out", str(tmp / "replay.mcap"), "--config", str(config)]) == 0
    return {"tlog": tlog, "replay": _states(tmp / "replay.mcap"), "result": result,
            "packets": sum(counts.values()), "config": str(config)}


def test_live_equals_replay_at_the_recorded_rate(tmp_path, approach):
    port = _free_port()
    # --max-age-s: on a machine this busy a stall could drop late records; here none may go
    live = Live(tmp_path, port, "--accept-system", "1", "--idle-exit-s", "1.5", "--rate-hz", "50",
                "--config", approach["config"], "--max-age-s", "20")
    played = _play(approach["tlog"], port)
    s = live.wait()
    assert int(played["sent"]) == approach["packets"]
    assert s["link"]["accepted"] == approach["packets"] and s["link"]["dropped"] == 0
    # the estimate equals runwaynav replay of the same log, state for state
    got, want = _states(live.out), approach["replay"]
    assert len(want) > 2000 and sorted(got) == sorted(want)
    assert max(np.abs(_vec(got[t]) - _vec(want[t])).max() for t in want) == 0.0
    # the recording of what was received replays to the same estimates
    from runwaynav.cli import main
    assert main(["replay", str(live.prefix) + ".received.tlog", "--out", str(tmp_path / "rec.mcap"),
                 "--config", approach["config"]]) == 0
    again = _states(tmp_path / "rec.mcap")
    assert sorted(again) == sorted(want)
    assert max(np.abs(_vec(again[t]) - _vec(want[t])).max() for t in want) == 0.0
    # what was sent: our own ids, every kind, and ODOMETRY holding the estimates
    sent = _sent(str(live.prefix) + ".sent.tlog")
    kinds = {m.get_type() for m in sent}
    assert {"HEARTBEAT", "ODOMETRY", "GLOBAL_POSITION_INT", "ESTIMATOR_STATUS"} <= kinds
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (1, 197) for m in sent)
    odo = [m for m in sent if m.get_type() == "ODOMETRY"]
    assert len(odo) == s["sent"]["estimates_sent"] > 100
    by_t = {t // 1000: v for t, v in got.items()}
    for m in odo[len(odo) // 4::50]:
        st = by_t[m.time_usec]
        np.testing.assert_allclose([m.x, m.y, m.z], st["p_BinN_m"], atol=1e-3)
        np.testing.assert_allclose(m.q, st["q_BtoN_wxyz"], atol=1e-6)
        assert m.frame_id == 1 and m.child_frame_id == 12 and np.isfinite(m.pose_covariance[0])
    hb = [m for m in sent if m.get_type() == "HEARTBEAT"]
    assert hb[-1].type == 18 and len(hb) >= 10  # onboard controller, about 1 Hz
    # latency is measured for every estimate sent but those of the records kept before the frame
    assert len(odo) - 5 <= s["latency_sent_ms"]["count"] <= len(odo)
    # and it navigates: the last sent position against the simulator's truth, in the site frame
    truth = approach["result"].truth[-1]
    rw_frame = approach["result"].scenario.runway.frame
    from datasets.geodesy import LocalFrame
    lat, lon, h = (float(x) for x in rw_frame.ned_to_geodetic(truth.p_BinN_m))
    gpi = [m for m in sent if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    site = LocalFrame(gpi.lat / 1e7, gpi.lon / 1e7, gpi.alt / 1000.0)
    # the estimate is at most ~0.25 s older than the truth's last sample (25 m/s)
    assert np.linalg.norm(site.geodetic_to_ned(lat, lon, h)) < 12.0


def test_with_a_runway_the_estimate_is_in_its_frame(tmp_path, approach):
    """``--runway septfonds``: ODOMETRY is in the runway's NED frame N, where the simulator's
    truth is."""
    port = _free_port()
    live = Live(tmp_path, port, "--runway", "septfonds", "--idle-exit-s", "1.5", "--max-age-s", "20")
    _play(approach["tlog"], port, "--speed", "4")
    s = live.wait()
    assert "septfonds" in s["rig"]
    truth = {t.t_ns: t for t in approach["result"].truth}
    odo = [m for m in _sent(str(live.prefix) + ".sent.tlog") if m.get_type() == "ODOMETRY"]
    err = [np.linalg.norm(np.array([m.x, m.y, m.z]) - truth[m.time_usec * 1000 - 10**10].p_BinN_m)
           for m in odo[len(odo) // 2:] if m.time_usec * 1000 - 10**10 in truth]
    assert len(err) > 20 and max(err) < 3.0, max(err)


def test_integrity_status_is_sent_and_equals_replay(tmp_path, approach):
    from runwaynav.cli import main

    assert main(["replay", str(approach["tlog"]), "--out", str(tmp_path / "ri.mcap"), "--integrity",
                 "--config", approach["config"]]) == 0
    port = _free_port()
    live = Live(tmp_path, port, "--integrity", "--config", approach["config"], "--max-age-s", "20",
                "--idle-exit-s", "1.5")
    _play(approach["tlog"], port, "--speed", "4")
    s = live.wait()
    want = _states(tmp_path / "ri.mcap", "/integrity/status")
    got = _states(live.out, "/integrity/status")
    assert len(want) > 20 and got == want
    ig = s["integrity"]
    assert ig["statuses"] == len(want) and ig["alerts"] == sum(v["alert"] for v in want.values())
    sent = _sent(str(live.prefix) + ".sent.tlog")
    hpl = [m.value for m in sent if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "HPL"]
    finite = {v for v in hpl if np.isfinite(v)}  # NaN: not computable yet
    assert finite and finite <= {float(np.float32(v["hpl_m"])) for v in want.values()
                                 if v["hpl_m"] is not None}
    quality = {m.quality for m in sent if m.get_type() == "ODOMETRY"}
    glitch = any(m.flags & 1024 for m in sent if m.get_type() == "ESTIMATOR_STATUS")
    assert quality <= {-1, *range(0, 101)}
    assert (-1 in quality) == glitch == (ig["alerts"] > 0)


@needs_fsbatt
def test_the_real_tlog_goes_through_link_and_decoder(tmp_path):
    """The shared bench tlog (ArduCopter, no GPS fix): every packet arrives, is decoded as by
    the tlog reader, is recorded byte for byte, and no frame (so no estimate) is made."""
    from datasets.logs import TlogReader

    port = _free_port()
    # its first HEARTBEAT is the ground station's (system 255): name the vehicle
    live = Live(tmp_path, port, "--accept-system", "1", "--idle-exit-s", "1.0")
    played = _play(FSBATT, port, "--speed", "10")
    s = live.wait()
    original = [b for _, b in read_tlog_packets(FSBATT)]
    received = [b for _, b in read_tlog_packets(str(live.prefix) + ".received.tlog")]
    assert int(played["sent"]) == len(original) == 1280
    assert received == [b for b in original if b[3] == 1]  # MAVLink 1: system id in byte 3
    reader = TlogReader(FSBATT)
    assert s["link"]["records"] == len(reader.read_all())
    assert s["link"]["rejected"] == {"wrong system id 255": 25, "wrong system id 51": 40,
                                     **reader.report().rejected}  # decoder: no 3-D fix
    assert s["rig"] is None and "no local frame" in live.stdout


def _mavproxy():
    try:
        import MAVProxy  # noqa: F401
    except ImportError:
        if not os.environ.get("CI"):
            pytest.skip("MAVProxy not installed (pip install mavproxy; the 'live' test extra)")
        raise
    return Path(sys.executable).with_name("mavproxy.py")


def test_through_mavproxy(tmp_path, approach):
    mavproxy = _mavproxy()
    a, b, probe = _free_port(), _free_port(), _free_port()
    live = Live(tmp_path, b, "--accept-system", "1", "--idle-exit-s", "1.5",
                "--config", approach["config"], "--max-age-s", "20")
    router = subprocess.Popen(
        [PY, str(mavproxy), f"--master=udpin:127.0.0.1:{a}", f"--out=udp:127.0.0.1:{b}",
         f"--out=udp:127.0.0.1:{probe}", "--daemon", "--non-interactive", "--no-state",
         "--default-modules="], cwd=tmp_path, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        # wait until the router forwards (a heartbeat sent to it comes out of the probe port)
        hb = Packer(1, 1).pack(Packer(1, 1).mav.heartbeat_encode(1, 3, 0, 0, 4))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ps:
            ps.bind(("127.0.0.1", probe))
            ps.settimeout(0.2)
            deadline = time.monotonic() + 30
            while True:
                assert time.monotonic() < deadline, "MAVProxy does not forward"
                send, close = udp_sender("127.0.0.1", a)
                send(hb)
                close()
                try:
                    ps.recv(1024)
                    break
                except socket.timeout:
                    continue
        _play(approach["tlog"], a, "--speed", "2")
        s = live.wait()
    finally:
        _kill(router)
    got, want = _states(live.out), approach["replay"]
    assert s["link"]["accepted"] >= 0.99 * approach["packets"]
    common = sorted(set(got) & set(want))
    assert len(common) >= 0.95 * len(want)
    diff = max(np.abs(_vec(got[t]) - _vec(want[t]))[:3].max() for t in common[len(common) // 2:])
    if s["link"]["lost"] == 0:
        assert diff == 0.0  # MAVProxy forwards the packets byte for byte
    else:
        assert diff < 0.5


def _resigned(tlog, key):
    """The tlog's packets re-packed by a MAVLink 2 sender signing with ``key``."""
    from pymavlink.dialects.v20 import ardupilotmega as mod

    parser = mod.MAVLink(None)
    parser.robust_parsing = True
    packer = Packer(1, 1, key)
    out = []
    for stamp, buf in read_tlog_packets(tlog):
        for msg in parser.parse_buffer(buf) or []:
            out.append((stamp, packer.pack(msg)))
    return out


def _send_timed(port, packets, speed=1.0):
    send, close = udp_sender("127.0.0.1", port)
    t0, w0 = packets[0][0], time.monotonic()
    for stamp, buf in packets:
        wait = w0 + (stamp - t0) / speed - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        send(buf)
    close()


def test_signing_accepts_signed_and_rejects_forged(tmp_path, approach):
    keyfile = tmp_path / "key.hex"
    keyfile.write_text(KEY.hex())
    signed = _resigned(approach["tlog"], KEY)
    forged = _resigned(approach["tlog"], bytes(32))[:400]
    unsigned = read_tlog_packets(approach["tlog"])[:400]
    port = _free_port()
    live = Live(tmp_path, port, "--signing-key-file", str(keyfile), "--accept-system", "1",
                "--idle-exit-s", "1.5", "--max-age-s", "20")
    _send_timed(port, forged + unsigned, speed=4)
    _send_timed(port, signed, speed=3)
    s = live.wait()
    assert s["link"]["accepted"] == len(signed)
    malformed = sum(n for k, n in s["link"]["rejected"].items() if "malformed" in k)
    assert malformed >= len(forged) + len(unsigned)
    assert s["outputs"]["estimates"] > 2000
    # what we send is signed with the same key
    sent = read_tlog_packets(str(live.prefix) + ".sent.tlog")
    assert sent and all(b[0] == 0xFD and b[2] & 0x01 for _, b in sent)


def test_impaired_link_is_counted_and_output_keeps_going(tmp_path, approach):
    port = _free_port()
    live = Live(tmp_path, port, "--idle-exit-s", "1.5", "--output-timeout-s", "0.3",
                "--queue-size", "300")
    played = _play(approach["tlog"], port, "--speed", "3", "--loss", "0.2", "--duplicate", "0.1",
                   "--reorder", "0.1", "--burst-every-s", "3", "--burst-s", "0.5", "--seed", "3")
    s = live.wait()
    link = s["link"]
    assert link["rejected"]["duplicate packet"] >= 0.8 * int(played["duplicated"]) > 50
    assert link["lost"] >= 0.8 * int(played["lost"]) and link["reordered"] > 50
    assert link["queue_high_water"] <= 300
    assert s["outputs"]["estimates"] > 1000
    # the late IMU samples are rejected by the filter, counted
    assert s["outputs"].get("imu rejected imu_time_backwards", 0) > 0
    # output never stalled for longer than the timeout plus a loop's slack: a blocked output
    # loop stalls for the length of a burst or more (seconds); a busy 2-core machine can
    # deschedule the process for a few hundred ms
    sent = _sent(str(live.prefix) + ".sent.tlog")
    odo = [k for k, m in enumerate(sent) if m.get_type() == "ODOMETRY"]
    assert len(odo) > 100
    gaps = np.diff([m._timestamp for m in sent[odo[0]:odo[-1] + 1]])
    assert gaps.max() <= 0.3 + 0.6, gaps.max()


def test_a_consumer_that_falls_behind_drops_the_oldest_and_stays_current(tmp_path, approach):
    port = _free_port()
    live = Live(tmp_path, port, "--idle-exit-s", "1.5", "--max-age-s", "0.05", "--rate-hz", "0")
    _play(approach["tlog"], port, "--speed", "40")  # 8000 IMU samples a second
    s = live.wait()
    processed = s["latency_processed_ms"]["count"] + s["before_frame_fed"]
    assert s["too_late_dropped"] > 100 and s["link"]["dropped"] == 0
    assert s["link"]["records"] == s["too_late_dropped"] + processed
    assert s["latency_processed_ms"]["max"] < 50 + 450  # max age plus a (slow) filter update
    assert s["outputs"]["estimates"] > 100


def test_reboot_and_link_drop_restart_the_filter(tmp_path, approach):
    """The sender streams the approach, falls silent for 1.5 s (its packets lost), then reboots
    (its clock starts again) and streams it again."""
    packets = read_tlog_packets(approach["tlog"])
    port = _free_port()
    live = Live(tmp_path, port, "--idle-exit-s", "1.5", "--output-timeout-s", "0.3")
    t_drop = packets[0][0] + 4.0
    first = [p for p in packets if not t_drop <= p[0] < t_drop + 1.5 * 4]
    _send_timed(port, first, speed=4)
    _send_timed(port, packets[: len(packets) // 2], speed=4)
    s = live.wait()
    reasons = [r["reason"] for r in s["restarts"]]
    assert any("without IMU" in r for r in reasons) and any("reboot" in r for r in reasons)
    assert s["link"]["reboots"] == 1 and s["link_events"].get("silence", 0) >= 1
    sent = _sent(str(live.prefix) + ".sent.tlog")
    odo = [m for m in sent if m.get_type() == "ODOMETRY"]
    # one restart for the silence and one for the reboot at least; a starved receiver thread on
    # a busy machine can add a silence of its own, so count rather than pin the values
    counters = sorted({m.reset_counter for m in odo})
    assert len(counters) >= 3 and counters == list(range(counters[0], counters[-1] + 1))
    # during the silence the output said it was stale
    stale = [m for m in sent if m.get_type() == "ESTIMATOR_STATUS" and m.flags == 0]
    assert stale and any(m.get_type() == "HEARTBEAT" and m.system_status == 5 for m in sent)
    # estimates continue after the reboot (ODOMETRY after the last restart)
    assert odo[-1].reset_counter == counters[-1] == len(s["restarts"])


def test_a_forged_packet_with_a_future_timestamp_does_not_lock_the_sender_out():
    """pymavlink 2.4.50's own check records a stream's timestamp before it verifies the
    signature (this test fails with it); the link's check verifies first."""
    from datasets.mavlink_link import LinkOptions, MavlinkLink
    from datasets.records import ImuSample

    good, forged = Packer(1, 1, KEY), Packer(1, 1, bytes(32))
    forged.mav.signing.timestamp = good.mav.signing.timestamp + 10**7  # 100 s ahead

    def stream(p, n):
        out = [p.pack(p.mav.heartbeat_encode(1, 3, 0, 0, 4))]
        return out + [p.pack(p.mav.highres_imu_encode(10**6 + 5000 * k, 0, 0, -9.8, 0, 0, 0, 0, 0, 0,
                                                      0, 0, 0, 0, 0b111111)) for k in range(n)]

    port = _free_port()
    with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}", accept_system=1, signing_key=KEY)) as link:
        time.sleep(0.1)
        send, close = udp_sender("127.0.0.1", port)
        for buf in stream(forged, 5) + stream(good, 20):
            send(buf)
            time.sleep(0.0005)
        close()
        got, deadline = [], time.monotonic() + 3.0
        while time.monotonic() < deadline and len(got) < 20:
            got += link.get(timeout_s=0.05)
    assert len([r for r in got if isinstance(r, ImuSample)]) == 20


_FRESH_SIGNED_LINK = """
import sys, time
from datasets.mavlink_link import LinkOptions, MavlinkLink
from runwaynav.mavlink_out import Packer, udp_sender
port, key = int(sys.argv[1]), bytes(range(1, 33))
forged = Packer(1, 1, bytes(32))
with MavlinkLink(LinkOptions(f"udpin:127.0.0.1:{port}", accept_system=1, signing_key=key)) as link:
    time.sleep(0.1)
    send, close = udp_sender("127.0.0.1", port)
    for k in range(6):
        send(forged.pack(forged.mav.heartbeat_encode(1, 3, 0, 0, 4)))
        time.sleep(0.01)
    time.sleep(0.3)
    st = link.stats()
print(st.accepted, sum(n for r, n in st.rejected.items() if "malformed" in r))
"""


def test_signing_holds_when_the_first_packet_switches_pymavlink_to_mavlink2():
    """A fresh interpreter (no MAVLINK20 in the environment) opens connections as MAVLink 1;
    pymavlink's switch to 2 on the first MAVLink 2 packet drops the signing set-up unless the
    link starts in MAVLink 2."""
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    r = subprocess.run([PY, "-c", _FRESH_SIGNED_LINK, str(_free_port())], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["0", "6"]


def test_a_tcp_link_that_drops_and_returns():
    """The autopilot's TCP server closes the connection and accepts again a second later: the
    link reconnects, reports the silence, and the records continue."""
    import threading

    from datasets.mavlink_link import LinkEvent, LinkOptions, MavlinkLink
    from datasets.records import ImuSample

    p = Packer(1, 1)
    imu = [p.pack(p.mav.highres_imu_encode(10**6 + 5000 * k, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                           0b111111)) for k in range(100)]
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(10)

    def serve():
        for part in (imu[:50], imu[50:]):
            conn, _ = srv.accept()
            conn.sendall(p.pack(p.mav.heartbeat_encode(1, 3, 0, 0, 4)))
            for buf in part:
                conn.sendall(buf)
                time.sleep(0.002)
            time.sleep(0.2)
            conn.close()
            time.sleep(1.2)

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    got, kinds = [], []
    with MavlinkLink(LinkOptions(f"tcp:127.0.0.1:{srv.getsockname()[1]}", silence_s=0.5)) as link:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(got) < 100:
            for _, item in link.get_items(0.1):
                if isinstance(item, LinkEvent):
                    kinds.append(item.kind)
                elif isinstance(item, ImuSample):
                    got.append(item)
    srv.close()
    assert [r.t_ns for r in got] == [10**9 + 5_000_000 * k for k in range(100)]
    assert kinds[:2] == ["silence", "resumed"]


def test_play_tlog_impairments_are_seeded_and_counted(approach):
    got = []
    counts = play_tlog(approach["tlog"], got.append, speed=1000.0,
                       impairments=Impairments(loss=0.2, duplicate=0.1, reorder=0.1, seed=1))
    n = approach["packets"]
    assert counts["sent"] + counts["lost"] == n and abs(counts["lost"] / n - 0.2) < 0.03
    assert len(got) == counts["sent"] + counts["duplicated"]
    again = []
    play_tlog(approach["tlog"], again.append, speed=1000.0,
              impairments=Impairments(loss=0.2, duplicate=0.1, reorder=0.1, seed=1))
    assert again == got


def test_odometry_covariances_rotate_into_the_message_frames():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((6, 6))
    P = A @ A.T
    yaw = np.radians(90.0)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    Pv = np.diag([1.0, 2.0, 3.0])
    pose, vel = odometry_covariances(R, P, Pv, 1e-4)
    full = np.zeros((6, 6))
    full[np.triu_indices(6)] = pose
    # position block: R P_t R^T; level attitude: Euler perturbations = body rotation vector
    np.testing.assert_allclose(full[:3, :3], np.triu(R @ P[3:, 3:] @ R.T), atol=1e-12)
    np.testing.assert_allclose(full[3:, 3:], np.triu(P[:3, :3]), atol=1e-12)
    v = np.zeros((6, 6))
    v[np.triu_indices(6)] = vel
    np.testing.assert_allclose(np.diag(v)[:3], [2.0, 1.0, 3.0], atol=1e-12)  # N/E swap in B
    np.testing.assert_allclose(np.diag(v)[3:], 1e-4)
    pose, _ = odometry_covariances(R, np.full((6, 6), np.nan), Pv, 1e-4)
    assert np.isnan(pose[0])  # unknown, as the message defines it


def test_latency_histogram_percentiles():
    from runwaynav.commands.live import LatencyHistogram

    h = LatencyHistogram()
    x = np.random.default_rng(1).exponential(2e6, 20_000).astype(int)  # ns, mean 2 ms
    for v in x:
        h.add(v)
    for q in (50, 99, 99.9):
        assert h.percentile_ms(q) == pytest.approx(np.percentile(x, q) / 1e6, rel=0.011)
    assert h.percentile_ms(100) == h.max_ns / 1e6 == x.max() / 1e6


def test_the_heap_trimmer_trims_at_most_once_per_interval():
    from runwaynav.commands.live import HEAP_TRIM_EVERY_S, HeapTrimmer

    now = [100.0]
    trimmer = HeapTrimmer(clock=lambda: now[0])
    assert trimmer.every_s == HEAP_TRIM_EVERY_S and trimmer.available  # glibc here
    done = []
    for step in range(100):  # 0.5 s apart: 50 s
        now[0] += 0.5
        done.append(trimmer.maybe_trim())
    assert trimmer.trims == sum(done) == int(50 // HEAP_TRIM_EVERY_S)
    assert not any(done[: int(HEAP_TRIM_EVERY_S / 0.5) - 1])  # not before the first interval
    assert trimmer.summary()["trims"] == trimmer.trims


def _rss_mb():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def test_the_heap_trimmer_gives_back_what_a_transient_peak_left():
    """The live process's RSS stepped up for good after a transient peak of C memory: freed,
    but kept by glibc (below memory still in use, or at the top under glibc's trim threshold:
    here the threshold is raised so that the 4 MB freed stay whatever else the process did)."""
    import ctypes

    from runwaynav.commands.live import HeapTrimmer

    M_TRIM_THRESHOLD = -1
    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    assert libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
    try:
        blocks = [libc.malloc(4000) for _ in range(1000)]
        for b in blocks:
            ctypes.memset(b, 1, 4000)  # resident
        pin = libc.malloc(4000)  # in use after them
        base = _rss_mb()
        for b in blocks:
            libc.free(b)
        kept = _rss_mb()
        assert kept > base - 1.0  # freed, still resident
        trimmer = HeapTrimmer(every_s=0.0)
        assert trimmer.maybe_trim()
        assert _rss_mb() < kept - 3.0  # the 4 MB given back
        assert trimmer.released == 1
        libc.free(pin)
    finally:
        libc.mallopt(M_TRIM_THRESHOLD, 128 * 1024)  # glibc's default


@pytest.mark.parametrize("kw, key", [
    ({"system_id": 0}, "system_id"), ({"messages": ("attitude",)}, "messages"),
    ({"rate_hz": -1.0}, "rate_hz"), ({"signing_key": b"x"}, "signing_key"),
    ({"timeout_s": 0.0}, "timeout_s"),
])
def test_bad_output_options(kw, key):
    with pytest.raises(ConfigError, match=key):
        OutputOptions(**kw)


@pytest.mark.parametrize("args, words", [
    (["live", "nosuchscheme:1:2:3"], "cannot open the link"),
    (["live", "udpin:127.0.0.1:0", "--signing-key-file", "/nonexistent/key"], "signing key"),
    (["live", "udpin:127.0.0.1:0", "--messages", "attitude"], "messages"),
    (["live", "udpin:127.0.0.1:0", "--gnss-latency-ms", "-3"], "gnss-latency-ms"),
])
def test_bad_command_lines_are_one_line_errors(args, words, capsys):
    from runwaynav.cli import main

    assert main([*args, "--no-record", "--duration-s", "1"]) == 2
    err = capsys.readouterr().err
    assert words in err and err.startswith("runwaynav: error:") and err.count("\n") == 1
