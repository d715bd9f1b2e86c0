"""An independent client of the Picket policy service: Python grpcio stubs
generated from proto/picket/policy/v1/policy.proto drive a running
picket-service over loopback and check what a fleet controller relies on.

Run through run.sh, which builds the venv, generates the stubs into a
temporary directory on PYTHONPATH, starts the server and passes
--target and --server-pid.
"""

import json
import argparse
import math
import os
import sys
import time
import traceback

import grpc
from google.protobuf import descriptor_pb2

from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1 import reflection_pb2, reflection_pb2_grpc
from picket.policy.v1 import policy_pb2 as pb
from picket.policy.v1 import policy_pb2_grpc as pb_grpc

SERVICE_NAME = "picket.policy.v1.PolicyService"
ESCORTS = 4
ATTACKERS = 3
TICKS = 50
# The actor window of the bundled checkpoint the test server serves.
_CHECKPOINT = os.environ.get(
    "PICKET_TEST_CHECKPOINT",
    os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../../checkpoints/default"),
)
with open(os.path.join(_CHECKPOINT, "manifest.json")) as _f:
    WINDOW = json.load(_f)["config"]["actor"]["window"]
CALL_TIMEOUT_S = 10.0  # generous: CI machines are shared; the server budget is 150 ms


def vec2(x, y):
    return pb.Vec2(x=x, y=y)


def tick_request(swarm, episode, t):
    """Tick t of a deterministic 4v3 episode: escorts on a 300 m ring around a
    moving HVU, three attackers closing from the east, every escort's radar
    tracking all three, optical seeing some of them, datalink sharing the rest."""
    hvu_x, hvu_y = 1000.0 + 5.0 * t, 2000.0
    attackers = [
        pb.AttackerKinematics(
            track_id=10 + i,
            position=vec2(3000.0 - 12.0 * t + 15.0 * math.sin(0.3 * t + i), 1500.0 + 400.0 * i),
            velocity=vec2(-12.0, 0.5 * math.cos(0.2 * t + i)),
        )
        for i in range(ATTACKERS)
    ]
    ring = [
        (hvu_x + 300.0 * math.cos(1.5708 * e + 0.01 * t), hvu_y + 300.0 * math.sin(1.5708 * e + 0.01 * t))
        for e in range(ESCORTS)
    ]
    escorts = []
    for e in range(ESCORTS):
        x, y = ring[e]
        escorts.append(
            pb.EscortObservation(
                escort_id=100 + e,
                nav=pb.Navigation(
                    position=vec2(x, y),
                    heading=1.5708 * e + 0.05 * math.sin(0.1 * t),
                    speed=6.0 + 0.1 * e,
                ),
                radar_tracks=[
                    pb.RadarTrack(
                        track_id=a.track_id,
                        position=vec2(a.position.x + 10.0 * (e - 1.5), a.position.y),
                        velocity=a.velocity,
                    )
                    for a in attackers
                ],
                optical_detections=[
                    pb.OpticalDetection(
                        position=a.position,
                        heading=math.pi,
                        speed=12.0,
                        kind=pb.CONTACT_KIND_ATTACKER,
                    )
                    for k, a in enumerate(attackers)
                    if (k + e + t) % 3 != 0
                ],
                friendlies=[
                    pb.FriendlyState(
                        escort_id=100 + f,
                        position=vec2(*ring[f]),
                        velocity=vec2(0.0, 0.0),
                    )
                    for f in range(ESCORTS)
                    if f != e
                ],
            )
        )
    return pb.ActRequest(
        swarm_id=swarm,
        episode_id=episode,
        tick=t,
        sim_time=0.2 * t,
        escorts=escorts,
        hvu=pb.HvuState(position=vec2(hvu_x, hvu_y), heading=0.0, speed=5.0, damage=0.0),
        attackers=attackers,
    )


def held_tasking(req):
    """A fleet planner's tasking for the tick, added to `req`: escorts held
    on the tracks in reverse order of the doctrine's (escort k on the k-th
    track from the last), the escorts past the tracks seconds on the
    first."""
    tracks = [a.track_id for a in req.attackers][::-1]
    for k, e in enumerate(req.escorts):
        second = k >= len(tracks)
        req.tasking.held.tasks.add(
            escort_id=e.escort_id, track_id=tracks[0 if second else k], second=second
        )


def meta(swarm):
    return (("x-swarm-id", swarm),)


def check_response(req, resp, fill):
    assert resp.swarm_id == req.swarm_id, (resp.swarm_id, req.swarm_id)
    assert resp.tick == req.tick, (resp.tick, req.tick)
    assert resp.mode == pb.SWARM_MODE_NORMAL, (
        f"tick {req.tick}: mode {pb.SwarmMode.Name(resp.mode)}, expected SWARM_MODE_NORMAL"
    )
    assert resp.model_version, "model_version is empty"
    assert resp.window_fill == fill, f"tick {req.tick}: window_fill {resp.window_fill}, expected {fill}"
    assert len(resp.actions) == len(req.escorts), (len(resp.actions), len(req.escorts))
    for a, e in zip(resp.actions, req.escorts):
        assert a.escort_id == e.escort_id, (a.escort_id, e.escort_id)
        for name in ("thrust", "rudder"):
            v = getattr(a, name)
            assert math.isfinite(v) and -1.0 <= v <= 1.0, f"tick {req.tick}: {name} {v}"


def actions_of(resp):
    return [(a.escort_id, a.thrust, a.rudder) for a in resp.actions]


class Client:
    def __init__(self, target):
        self.channel = grpc.insecure_channel(target)
        self.policy = pb_grpc.PolicyServiceStub(self.channel)
        self.health = health_pb2_grpc.HealthStub(self.channel)
        self.reflection = reflection_pb2_grpc.ServerReflectionStub(self.channel)
        self.unary_actions = None  # actions of the unary episode, for the stream test


def wait_serving(client, server_pid, limit_s=120.0):
    """Polls grpc.health.v1 until the policy service reports SERVING."""
    deadline = time.monotonic() + limit_s
    last = None
    while time.monotonic() < deadline:
        if server_pid is not None:
            try:
                os.kill(server_pid, 0)
            except ProcessLookupError:
                raise AssertionError(f"picket-service (pid {server_pid}) exited before serving")
        try:
            r = client.health.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=2.0)
            if r.status == health_pb2.HealthCheckResponse.SERVING:
                return
            last = health_pb2.HealthCheckResponse.ServingStatus.Name(r.status)
        except grpc.RpcError as e:
            last = f"{e.code()}: {e.details()}"
        try:
            grpc.channel_ready_future(client.channel).result(timeout=0.5)
        except grpc.FutureTimeoutError:
            pass
    raise AssertionError(f"{SERVICE_NAME} not SERVING within {limit_s} s (last: {last})")


def test_health_reports_serving(client):
    r = client.health.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=CALL_TIMEOUT_S)
    assert r.status == health_pb2.HealthCheckResponse.SERVING, r
    r = client.health.Check(health_pb2.HealthCheckRequest(service=""), timeout=CALL_TIMEOUT_S)
    assert r.status == health_pb2.HealthCheckResponse.SERVING, r


def test_reflection_describes_the_policy_service(client):
    reqs = [
        reflection_pb2.ServerReflectionRequest(list_services=""),
        reflection_pb2.ServerReflectionRequest(file_containing_symbol=SERVICE_NAME),
    ]
    out = list(client.reflection.ServerReflectionInfo(iter(reqs), timeout=CALL_TIMEOUT_S))
    assert len(out) == 2, out
    names = {s.name for s in out[0].list_services_response.service}
    assert SERVICE_NAME in names, names
    assert "grpc.health.v1.Health" in names, names
    files = [descriptor_pb2.FileDescriptorProto.FromString(b) for b in out[1].file_descriptor_response.file_descriptor_proto]
    services = {f"{f.package}.{s.name}": [m.name for m in s.method] for f in files for s in f.service}
    assert services.get(SERVICE_NAME) == ["Act", "ActStream", "EndEpisode"], services


def test_act_episode(client):
    swarm, episode = "py-swarm-unary", "ep-1"
    client.unary_actions = []
    for t in range(TICKS):
        req = tick_request(swarm, episode, t)
        resp = client.policy.Act(req, metadata=meta(swarm), timeout=CALL_TIMEOUT_S)
        check_response(req, resp, min(t + 1, WINDOW))
        client.unary_actions.append(actions_of(resp))
    fills_reached = WINDOW
    assert TICKS > fills_reached
    # The policy reacts to its observations: not every tick is the same answer.
    assert len({tuple(a) for a in client.unary_actions}) > 1, "every tick got identical actions"


def test_act_stream_answers_each_request_in_order_like_act(client):
    swarm, episode = "py-swarm-stream", "ep-1"
    reqs = [tick_request(swarm, episode, t) for t in range(TICKS)]
    resps = list(client.policy.ActStream(iter(reqs), metadata=meta(swarm), timeout=60.0))
    assert len(resps) == len(reqs), f"{len(resps)} responses to {len(reqs)} requests"
    for t, (req, resp) in enumerate(zip(reqs, resps)):
        check_response(req, resp, min(t + 1, WINDOW))
    # The same ticks in a fresh session give the same deterministic actions as Act.
    assert client.unary_actions is not None, "test_act_episode must run first"
    worst = 0.0
    for u, s in zip(client.unary_actions, (actions_of(r) for r in resps)):
        for (ue, ut, ur), (se, st, sr) in zip(u, s):
            assert ue == se
            worst = max(worst, abs(ut - st), abs(ur - sr))
    assert worst < 1e-5, f"ActStream and Act differ by {worst}"


def test_an_answer_explains_itself_when_asked(client):
    swarm, episode = "py-swarm-attention", "ep-1"
    for t in range(TICKS):
        req = tick_request(swarm, episode, t)
        asked = t % 2 == 0
        if asked:
            req.attention.top_entities = 2
            req.attention.per_head = True
        resp = client.policy.Act(req, metadata=meta(swarm), timeout=CALL_TIMEOUT_S)
        check_response(req, resp, min(t + 1, WINDOW))
        if not asked:
            assert len(resp.attention) == 0, f"tick {t} did not ask: {resp.attention}"
            continue
        assert [a.escort_id for a in resp.attention] == [e.escort_id for e in req.escorts]
        for a in resp.attention:
            m = a.modalities
            total = m.ego + m.radar + m.optical + m.friendly + m.threats + m.tactical
            assert abs(total - 1.0) < 1e-4, f"tick {t}: modality weights sum to {total}"
            assert len(a.temporal) == min(t + 1, WINDOW), (t, len(a.temporal))
            assert abs(sum(a.temporal) - 1.0) < 1e-4, f"tick {t}: temporal sums to {sum(a.temporal)}"
            assert a.temporal_heads, "per_head was asked"
            for head in a.temporal_heads:
                assert abs(sum(head.weights) - 1.0) < 1e-4
            threats = [e for e in a.entities if e.kind == pb.ENTITY_KIND_THREAT]
            assert len(threats) == min(2, len(req.attackers)), (threats, len(req.attackers))
            ids = {k.track_id for k in req.attackers}
            assert all(e.id in ids and 0.0 <= e.weight <= 1.0 for e in threats), threats
    client.policy.EndEpisode(pb.EndEpisodeRequest(swarm_id=swarm, episode_id=episode), timeout=CALL_TIMEOUT_S)
    req = tick_request("py-swarm-attention-bad", "ep-1", 0)
    req.attention.top_entities = 1000
    expect_invalid(
        lambda: client.policy.Act(req, metadata=meta("py-swarm-attention-bad"), timeout=CALL_TIMEOUT_S),
        "attention.top_entities",
    )


def expect_invalid(call, *needles):
    try:
        call()
    except grpc.RpcError as e:
        assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, f"{e.code()}: {e.details()}"
        for n in needles:
            assert n in e.details(), f"{n!r} not in {e.details()!r}"
        return e.details()
    raise AssertionError("the call succeeded; expected INVALID_ARGUMENT")


def test_the_fleets_tasking_is_followed_and_a_bad_one_named(client):
    """`ActRequest.tasking`: a fleet planner's tasks change what the actor
    does; one naming an escort the request does not hold is refused."""
    answers = {}
    for swarm in ("py-swarm-plain", "py-swarm-tasked"):
        answers[swarm] = []
        for t in range(30):
            req = tick_request(swarm, "ep-tasking", t)
            if swarm.endswith("tasked"):
                held_tasking(req)
            resp = client.policy.Act(req, metadata=meta(swarm), timeout=CALL_TIMEOUT_S)
            check_response(req, resp, min(t + 1, WINDOW))
            answers[swarm].append(actions_of(resp))
    assert answers["py-swarm-plain"] != answers["py-swarm-tasked"], "the tasking changed nothing"
    swarm = "py-swarm-bad-tasking"
    req = tick_request(swarm, "ep-bad", 0)
    req.tasking.held.tasks.add(escort_id=999, track_id=10)
    expect_invalid(
        lambda: client.policy.Act(req, metadata=meta(swarm), timeout=CALL_TIMEOUT_S),
        "tasking.held.tasks[0].escort_id",
        "999",
    )


def test_nan_heading_is_invalid_argument_naming_the_field(client):
    swarm = "py-swarm-bad"
    req = tick_request(swarm, "ep-nan", 0)
    req.escorts[1].nav.heading = float("nan")
    expect_invalid(
        lambda: client.policy.Act(req, metadata=meta(swarm), timeout=CALL_TIMEOUT_S),
        "escorts[1].nav.heading",
    )
    # The refusal opened no session.
    r = client.policy.EndEpisode(pb.EndEpisodeRequest(swarm_id=swarm, episode_id="ep-nan"), timeout=CALL_TIMEOUT_S)
    assert not r.ended, r


def test_header_body_swarm_mismatch_is_invalid_argument(client):
    req = tick_request("py-swarm-a", "ep-1", 0)
    expect_invalid(
        lambda: client.policy.Act(req, metadata=meta("py-swarm-b"), timeout=CALL_TIMEOUT_S),
        "swarm_id",
        "x-swarm-id",
    )


def test_a_bad_request_ends_the_stream_with_its_status(client):
    swarm = "py-swarm-stream-bad"
    reqs = [tick_request(swarm, "ep-1", t) for t in range(3)]
    reqs[2].hvu.speed = float("inf")
    got = []
    try:
        for r in client.policy.ActStream(iter(reqs), metadata=meta(swarm), timeout=60.0):
            got.append(r)
    except grpc.RpcError as e:
        assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, f"{e.code()}: {e.details()}"
        assert "hvu.speed" in e.details(), e.details()
    else:
        raise AssertionError("the stream ended without an error")
    assert [r.tick for r in got] == [0, 1], [r.tick for r in got]
    client.policy.EndEpisode(pb.EndEpisodeRequest(swarm_id=swarm, episode_id="ep-1"), timeout=CALL_TIMEOUT_S)


def test_end_episode_frees_the_session_once(client):
    end = pb.EndEpisodeRequest(swarm_id="py-swarm-unary", episode_id="ep-1")
    r = client.policy.EndEpisode(end, timeout=CALL_TIMEOUT_S)
    assert r.ended, r
    assert r.ticks == TICKS, r
    r = client.policy.EndEpisode(end, timeout=CALL_TIMEOUT_S)
    assert not r.ended, r
    # A new tick of the ended episode starts a fresh session with an empty window.
    req = tick_request("py-swarm-unary", "ep-1", TICKS)
    resp = client.policy.Act(req, metadata=meta("py-swarm-unary"), timeout=CALL_TIMEOUT_S)
    check_response(req, resp, 1)
    r = client.policy.EndEpisode(end, timeout=CALL_TIMEOUT_S)
    assert r.ended and r.ticks == 1, r


TESTS = [
    test_health_reports_serving,
    test_reflection_describes_the_policy_service,
    test_act_episode,
    test_act_stream_answers_each_request_in_order_like_act,
    test_an_answer_explains_itself_when_asked,
    test_the_fleets_tasking_is_followed_and_a_bad_one_named,
    test_nan_heading_is_invalid_argument_naming_the_field,
    test_header_body_swarm_mismatch_is_invalid_argument,
    test_a_bad_request_ends_the_stream_with_its_status,
    test_end_episode_frees_the_session_once,
]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--target", required=True, help="host:port of a running picket-service")
    ap.add_argument("--server-pid", type=int, help="its pid, to fail fast if it dies")
    args = ap.parse_args()

    client = Client(args.target)
    try:
        wait_serving(client, args.server_pid)
    except AssertionError as e:
        print(f"grpc_client: server not ready: {e}")
        print("grpc_client: 0 passed, 1 failed")
        return 1
    passed = failed = 0
    for test in TESTS:
        start = time.monotonic()
        try:
            test(client)
        except Exception:  # noqa: BLE001 - report every failure and go on
            failed += 1
            print(f"FAIL {test.__name__}\n{traceback.format_exc()}")
        else:
            passed += 1
            print(f"ok   {test.__name__} ({time.monotonic() - start:.2f} s)")
    print(f"grpc_client: {passed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
