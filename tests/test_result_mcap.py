"""The result MCAP (fusion.outputs.ResultMcapWriter, used by replay, live and analyze) and the
one JSON helper (fusion.outputs.jsonable)."""
import enum
import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from fusion.outputs import (
    RESULT_TOPICS, AidStatus, FilterEvent, IntegrityEvent, IntegrityStatus, ResultMcapWriter,
    Sensor, SmoothedState, StateEstimate, integrity_json_schema, json_schema, jsonable,
    write_result_mcap,
)


class _Colour(enum.Enum):
    RED = "red"


class _Level(enum.IntEnum):
    HIGH = 3


def test_jsonable_nested_values():
    nan, inf = float("nan"), float("inf")
    value = {
        1: (np.float32(0.5), np.int64(7), np.bool_(True), nan, -inf),
        "a": [np.array([[1.0, nan], [inf, 2.0]]), np.array([1, 2], np.int32),
              np.array([True, False])],
        "e": (Sensor.GNSS, _Colour.RED, _Level.HIGH),
        "s": "x", "n": None, "f": 1.25, "b": False,
    }
    out = jsonable(value)
    assert out == {
        "1": [0.5, 7, True, None, None],
        "a": [[[1.0, None], [None, 2.0]], [1, 2], [True, False]],
        "e": ["gnss", "red", 3], "s": "x", "n": None, "f": 1.25, "b": False,
    }
    assert type(out["1"][1]) is int and type(out["1"][2]) is bool and type(out["e"][2]) is int
    json.dumps(out, allow_nan=False)  # JSON has no NaN: none left


def test_jsonable_arrays_fast_and_element_paths_agree():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    b = a.copy()
    b[2, 3] = np.nan
    assert jsonable(a) == a.tolist()
    got = jsonable(b)
    assert got[2][3] is None
    assert [v for r in got for v in r if v is not None] == [v for v in b.ravel().tolist()
                                                           if not math.isnan(v)]
    assert jsonable(np.float64(np.inf)) is None and jsonable(np.array(2.5)) == 2.5
    assert jsonable(np.array([], float)) == []
    o = object()
    assert jsonable(o) is o  # anything else is returned as it is


def _outputs():
    z3, q = np.zeros(3), np.array([0.5, 0.5, -0.5, 0.5])
    cov = np.eye(6)
    cov[0, 0] = np.nan  # not computed
    est = StateEstimate(2_000_000_000, np.array([1.0, -2.0, -30.0]), z3 + 50.0, q, z3, z3, 0.1,
                        1_990_000_000, cov, np.eye(3))
    sm = SmoothedState(1_500_000_000, np.array([0.5, -1.0, -31.0]), z3, q, z3, z3, 0.0, True,
                       np.full((6, 6), np.nan), np.full((3, 3), np.nan))
    aid = AidStatus("gnss", 1_800_000_000, 1_950_000_000, np.array([0.1, 0.2, 0.3]), np.eye(3),
                    float("nan"), False, "innovation_gate", "beyond the gate")
    ev = FilterEvent(-5, "metadata", "a note")  # before the time origin: written at 0
    st = IntegrityStatus(2_000_000_000, 12.0, float("nan"), 40.0, 35.0, True, False, ("gnss",),
                         "-gnss", {"gnss": 1.5}, {"gnss": 5.3}, {"gnss": [0.1, 0.2, 0.3]},
                         {"gnss": [1.0, 2.0, 3.0]}, {"baro": 0.4}, [1.0, 2.0, 0.5])
    ie = IntegrityEvent(2_000_000_000, "sensor_excluded", "gnss", "test above threshold",
                        {"ratio": np.float64(3.2), "bad": float("inf")})
    return [est, sm, aid, ev, st, ie, "not an output"]


def _read(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        msgs = [(ch.topic, sc.name, json.loads(sc.data) if sc.encoding == "jsonschema" else None,
                 m.log_time, m.publish_time, m.data) for sc, ch, m in r.iter_messages()]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return msgs, meta


def test_each_output_on_its_channel_with_its_schema(tmp_path):
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    outs = _outputs()
    path = tmp_path / "result.mcap"
    with ResultMcapWriter(path, {"generator": "test"}) as w:
        for o in outs:
            w.write(o)
        w.write_positions("/reference/ap/pose", [1.0, 2.5], [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert w.skipped == {"str": 1}
    msgs, meta = _read(path)
    assert any(d.get("generator") == "test" for d in meta.values())
    by_topic = {}
    for m in msgs:
        by_topic.setdefault(m[0], []).append(m)
    assert sorted(by_topic) == sorted([
        "/fusion/state", "/fusion/state/pose", "/fusion/smoothed", "/fusion/smoothed/pose",
        "/fusion/aid/gnss", "/fusion/events", "/integrity/status", "/integrity/events",
        "/reference/ap/pose"])
    for o in outs[:6]:
        topic = RESULT_TOPICS[type(o)] + ("/gnss" if isinstance(o, AidStatus) else "")
        (_, name, schema, log_t, pub_t, data), = by_topic[topic]
        assert name == f"runwaynav.{type(o).__name__}"
        want_schema = (integrity_json_schema if isinstance(o, (IntegrityStatus, IntegrityEvent))
                       else json_schema)(type(o))
        assert schema == want_schema
        payload = json.loads(data)
        assert payload == jsonable(o.payload()) == o.payload()
        assert set(payload) == set(schema["required"])
        assert pub_t == max(o.t_ns, 0)
        assert log_t == (o.arrival_t_ns if isinstance(o, AidStatus) else max(o.t_ns, 0))
    assert json.loads(by_topic["/fusion/state"][0][5])["cov_pose"][0][0] is None
    for topic, o in (("/fusion/state/pose", outs[0]), ("/fusion/smoothed/pose", outs[1])):
        (_, name, _, log_t, _, data), = by_topic[topic]
        pose = PoseInFrame.FromString(data)
        assert name == "foxglove.PoseInFrame" and pose.frame_id == "ned" and log_t == o.t_ns
        assert pose.timestamp.seconds * 10**9 + pose.timestamp.nanos == o.t_ns
        p, q = pose.pose.position, pose.pose.orientation
        assert [p.x, p.y, p.z] == o.p_BinN_m.tolist()
        assert [q.w, q.x, q.y, q.z] == o.q_BtoN_wxyz.tolist()
    track = [PoseInFrame.FromString(m[5]) for m in by_topic["/reference/ap/pose"]]
    assert [m[3] for m in by_topic["/reference/ap/pose"]] == [1_000_000_000, 2_500_000_000]
    assert [(t.pose.position.z, t.pose.orientation.w, t.pose.orientation.x) for t in track] == [
        (3.0, 1.0, 0.0), (6.0, 1.0, 0.0)]


def test_replay_and_live_write_the_same_bytes(tmp_path):
    # replay writes a whole run at once, live output by output as they come: one writer
    from runwaynav.commands.replay import write_result_mcap as replay_write

    outs = _outputs()[:6] * 3
    meta = {"generator": "test", "estimator": "graph"}
    replay_write(tmp_path / "a.mcap", outs, meta, {"/reference/gnss/pose": ([0.5], [[1, 2, 3]])})
    write_result_mcap(tmp_path / "b.mcap", iter(outs), meta,
                      {"/reference/gnss/pose": ([0.5], [[1, 2, 3]])})
    with ResultMcapWriter(tmp_path / "c.mcap", meta) as w:
        for o in outs:
            w.write(o)
        w.write_positions("/reference/gnss/pose", [0.5], [[1, 2, 3]])
    a = (tmp_path / "a.mcap").read_bytes()
    assert a == (tmp_path / "b.mcap").read_bytes() == (tmp_path / "c.mcap").read_bytes()


def test_a_writer_on_an_unwritable_path_is_a_clear_error(tmp_path):
    with pytest.raises(OSError):
        ResultMcapWriter(tmp_path / "no such dir" / "r.mcap", {})
