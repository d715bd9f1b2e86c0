"""One escort mission against the Picket policy service, from Python.

A fleet controller's loop in miniature: a small kinematic world (four escorts
around a high-value unit, three attackers closing in) is observed every
200 ms tick, the observations go to `PolicyService/Act` with the `x-swarm-id`
routing header and a deadline, the escorts steer by the thrust and rudder
that come back, and the episode ends with `EndEpisode`. Every answer is
checked (ids, ranges, mode, window fill); any error or inconsistency ends
the run with exit status 1.

Stubs are generated from the repository's .proto (nothing generated is
committed); see README.md beside this file:

    python -m grpc_tools.protoc -I proto --python_out=gen --grpc_python_out=gen \\
        picket/policy/v1/policy.proto
    PYTHONPATH=gen python examples/python/episode.py --target 127.0.0.1:50051
"""

import argparse
import math
import statistics
import sys
import time
import uuid

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from picket.policy.v1 import policy_pb2 as pb
from picket.policy.v1 import policy_pb2_grpc as pb_grpc

SERVICE = "picket.policy.v1.PolicyService"
DT = 0.2  # s, the control tick
ESCORT_IDS = [1, 2, 3, 4]
RADAR_RANGE = 3000.0  # m
OPTICAL_RANGE = 800.0  # m
OPTICAL_HALF_FOV = math.radians(30.0)
WEAPON_RANGE = 200.0  # m: attackers this close damage the HVU
DAMAGE_RATE = 3.0  # points per second per attacker in range
INTERCEPT_RANGE = 60.0  # m: an escort this close neutralizes an attacker
DAMAGE_LIMIT = 100.0  # the HVU is lost
MAX_SPEED = 12.0  # m/s
ACCEL = 2.0  # m/s^2 at full thrust
TURN_RATE = math.radians(20.0)  # rad/s at full rudder
MODES = {
    pb.SWARM_MODE_NORMAL: "NORMAL",
    pb.SWARM_MODE_DEFENSIVE_OVERRIDE: "DEFENSIVE_OVERRIDE",
    pb.SWARM_MODE_OPERATOR_HOLD: "OPERATOR_HOLD",
    pb.SWARM_MODE_FALLBACK: "FALLBACK",
}


class Boat:
    def __init__(self, x, y, heading, speed):
        self.x, self.y, self.heading, self.speed = x, y, heading, speed

    def velocity(self):
        return self.speed * math.cos(self.heading), self.speed * math.sin(self.heading)

    def step(self, dt):
        vx, vy = self.velocity()
        self.x += vx * dt
        self.y += vy * dt


def dist(a, b):
    return math.hypot(a.x - b.x, a.y - b.y)


def wrap(angle):
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class World:
    """The escort mission the client observes: deterministic, no randomness."""

    def __init__(self):
        self.hvu = Boat(2000.0, 5000.0, 0.0, 6.0)
        self.escorts = {
            eid: Boat(2000.0 + 300.0 * math.cos(k * math.pi / 2), 5000.0 + 300.0 * math.sin(k * math.pi / 2), 0.0, 6.0)
            for k, eid in enumerate(ESCORT_IDS)
        }
        self.attackers = {}
        for k, (bearing, rng) in enumerate([(0.3, 700.0), (-0.4, 900.0), (1.2, 600.0)]):
            a = Boat(self.hvu.x + rng * math.cos(bearing), self.hvu.y + rng * math.sin(bearing), 0.0, 10.0)
            self.attackers[10 + k] = a
        self.damage = 0.0
        self.neutralized = 0

    def request(self, swarm, episode, tick):
        def v2(x, y):
            return pb.Vec2(x=x, y=y)

        fused = {}
        escorts = []
        for eid, e in self.escorts.items():
            radar, optical = [], []
            for tid, a in self.attackers.items():
                d = dist(e, a)
                avx, avy = a.velocity()
                if d <= RADAR_RANGE:
                    radar.append(pb.RadarTrack(track_id=tid, position=v2(a.x, a.y), velocity=v2(avx, avy)))
                    fused[tid] = pb.AttackerKinematics(track_id=tid, position=v2(a.x, a.y), velocity=v2(avx, avy))
                bearing = math.atan2(a.y - e.y, a.x - e.x)
                if d <= OPTICAL_RANGE and abs(wrap(bearing - e.heading)) <= OPTICAL_HALF_FOV:
                    optical.append(pb.OpticalDetection(position=v2(a.x, a.y), heading=a.heading, speed=a.speed,
                                                       kind=pb.CONTACT_KIND_ATTACKER))
            friendlies = [
                pb.FriendlyState(escort_id=oid, position=v2(o.x, o.y), velocity=v2(*o.velocity()))
                for oid, o in self.escorts.items() if oid != eid
            ]
            escorts.append(pb.EscortObservation(
                escort_id=eid,
                nav=pb.Navigation(position=v2(e.x, e.y), heading=wrap(e.heading), speed=e.speed),
                radar_tracks=radar, optical_detections=optical, friendlies=friendlies))
        return pb.ActRequest(
            swarm_id=swarm, episode_id=episode, tick=tick, sim_time=tick * DT,
            escorts=escorts,
            hvu=pb.HvuState(position=v2(self.hvu.x, self.hvu.y), heading=self.hvu.heading,
                            speed=self.hvu.speed, damage=self.damage),
            attackers=list(fused.values()))

    def step(self, actions):
        for a in actions:
            e = self.escorts[a.escort_id]
            e.speed = min(MAX_SPEED, max(0.0, e.speed + a.thrust * ACCEL * DT))
            e.heading = wrap(e.heading + a.rudder * TURN_RATE * DT)
            e.step(DT)
        self.hvu.step(DT)
        for tid, a in list(self.attackers.items()):
            a.heading = math.atan2(self.hvu.y - a.y, self.hvu.x - a.x)
            a.step(DT)
            if dist(a, self.hvu) <= WEAPON_RANGE:
                self.damage += DAMAGE_RATE * DT
            if any(dist(a, e) <= INTERCEPT_RANGE for e in self.escorts.values()):
                del self.attackers[tid]
                self.neutralized += 1

    def done(self):
        return not self.attackers or self.damage >= DAMAGE_LIMIT


def fail(msg):
    print(f"episode: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", default="127.0.0.1:50051", help="host:port of the policy service (or the router)")
    ap.add_argument("--ticks", type=int, default=300, help="tick limit of the episode (300 ticks = 60 s)")
    ap.add_argument("--deadline-ms", type=int, default=200, help="gRPC deadline of each Act")
    ap.add_argument("--window", type=int, default=16, help="upper bound of the served checkpoint's actor window (checkpoints/default has 8; see its manifest.json config.actor.window)")
    a = ap.parse_args()

    swarm = "py-example"
    episode = f"ep-{uuid.uuid4().hex[:12]}"
    with grpc.insecure_channel(a.target) as channel:
        grpc.channel_ready_future(channel).result(timeout=30)
        health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=SERVICE), timeout=5)
        if health.status != health_pb2.HealthCheckResponse.SERVING:
            fail(f"{SERVICE} is not SERVING: {health}")
        stub = pb_grpc.PolicyServiceStub(channel)
        # The routing header: a router (deploy/k8s) hashes it to keep the
        # swarm on one replica; the service refuses it if it disagrees with swarm_id.
        metadata = (("x-swarm-id", swarm),)

        world = World()
        modes, versions, latencies = {}, set(), []
        last_fill = 0
        ticks = 0
        for tick in range(1, a.ticks + 1):
            req = world.request(swarm, episode, tick)
            t0 = time.perf_counter()
            try:
                resp = stub.Act(req, timeout=a.deadline_ms / 1000.0, metadata=metadata)
            except grpc.RpcError as e:
                fail(f"tick {tick}: Act failed: {e.code().name}: {e.details()}")
            latencies.append((time.perf_counter() - t0) * 1000.0)
            ticks = tick
            if resp.swarm_id != swarm or resp.tick != tick:
                fail(f"tick {tick}: answer for swarm {resp.swarm_id!r} tick {resp.tick}")
            if [x.escort_id for x in resp.actions] != ESCORT_IDS:
                fail(f"tick {tick}: actions for escorts {[x.escort_id for x in resp.actions]}, want {ESCORT_IDS}")
            for x in resp.actions:
                for v in (x.thrust, x.rudder):
                    if not (math.isfinite(v) and -1.0 <= v <= 1.0):
                        fail(f"tick {tick}: escort {x.escort_id}: action {v} outside [-1, 1]")
            if resp.mode not in MODES:
                fail(f"tick {tick}: mode {resp.mode}")
            if not resp.model_version:
                fail(f"tick {tick}: empty model_version")
            if resp.mode == pb.SWARM_MODE_NORMAL:
                # The window fills one tick at a time up to the actor window.
                if not (1 <= resp.window_fill <= a.window) or resp.window_fill < last_fill:
                    fail(f"tick {tick}: window_fill {resp.window_fill} after {last_fill}")
                last_fill = resp.window_fill
            modes[MODES[resp.mode]] = modes.get(MODES[resp.mode], 0) + 1
            versions.add(resp.model_version)
            world.step(resp.actions)
            if world.done():
                break

        end = stub.EndEpisode(pb.EndEpisodeRequest(swarm_id=swarm, episode_id=episode), timeout=5, metadata=metadata)
        if not end.ended or not (1 <= end.ticks <= ticks):
            fail(f"EndEpisode: {end} after {ticks} ticks")
        if modes.get("FALLBACK", 0) == 0 and end.ticks != ticks:
            fail(f"EndEpisode counted {end.ticks} ticks, {ticks} were sent and none fell back")
        again = stub.EndEpisode(pb.EndEpisodeRequest(swarm_id=swarm, episode_id=episode), timeout=5, metadata=metadata)
        if again.ended:
            fail("a second EndEpisode still found the session")
        if modes.get("NORMAL", 0) == 0:
            fail(f"no tick was answered by the model: {modes}")

    lat = sorted(latencies)
    outcome = "attackers neutralized" if not world.attackers else (
        "HVU lost" if world.damage >= DAMAGE_LIMIT else "tick limit")
    print(f"episode {episode}: {ticks} ticks ({outcome}), HVU damage {world.damage:.1f}, "
          f"{world.neutralized}/3 attackers neutralized")
    print(f"modes {modes}, model versions {sorted(versions)}, final window fill {last_fill}")
    print(f"Act round trip ms: median {statistics.median(lat):.2f}, p99 {lat[int(0.99 * (len(lat) - 1))]:.2f}, max {lat[-1]:.2f}")
    print(f"EndEpisode: ended={end.ended} ticks={end.ticks}")


if __name__ == "__main__":
    main()
