"""One swarm paced at the fleet's control rate, measured by an independent
client: Python grpcio, blocking stub, one `Act` per tick of a 4v3 episode
(the same requests the client test sends), then the same calls flat out.

Prints one Markdown row per phase: round trip p50/p90/p99/p99.9/max in ms
and the server's own `server_compute_us` median, with the answers' modes.
Then the same two phases with `grpc.health.v1.Health/Check` on the same
channel: a call the server answers without the model, so its round trip
is the floor this client and the transport put under every `Act`.
Run through service/benches/paced/run.sh (it starts the service and passes
--target).
"""

import argparse
import time

from test_client import SERVICE_NAME, Client, health_pb2, held_tasking, meta, pb, tick_request, wait_serving


def percentile(sorted_ms, p):
    return sorted_ms[min(len(sorted_ms) - 1, round((len(sorted_ms) - 1) * p))]


def run(client, swarm, ticks, rate_hz, health=False, attention=False, tasking=False):
    """One phase: `ticks` calls at `rate_hz` (0: back to back), `Act` on
    the ticks of an episode (each asking for the policy's attention with
    `attention`, each carrying a fleet planner's tasking with `tasking`)
    or, with `health`, `Health/Check`."""
    period = 1.0 / rate_hz if rate_hz > 0 else 0.0
    rtt, server, modes = [], [], {}
    check = health_pb2.HealthCheckRequest(service=SERVICE_NAME)
    next_at = time.monotonic()
    for t in range(ticks):
        if period:
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            next_at += period
        if health:
            start = time.perf_counter()
            resp = client.health.Check(check, timeout=0.2)
            rtt.append((time.perf_counter() - start) * 1e3)
            name = health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)
        else:
            req = tick_request(swarm, "paced", t)
            if attention:
                req.attention.SetInParent()
            if tasking:
                held_tasking(req)
            start = time.perf_counter()
            resp = client.policy.Act(req, metadata=meta(swarm), timeout=0.2)
            rtt.append((time.perf_counter() - start) * 1e3)
            server.append(resp.server_compute_us / 1e3)
            name = pb.SwarmMode.Name(resp.mode).removeprefix("SWARM_MODE_")
        modes[name] = modes.get(name, 0) + 1
    # The first window's ticks warm the session; report the rest.
    skip = min(20, ticks // 10)
    return sorted(rtt[skip:]), sorted(server[skip:]), modes


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--target", required=True)
    ap.add_argument("--label", default="service")
    ap.add_argument("--ticks", type=int, default=500)
    ap.add_argument("--rate-hz", type=float, default=5.0)
    ap.add_argument("--attention", action="store_true", help="every Act asks for the policy's attention")
    ap.add_argument("--tasking", action="store_true", help="every Act carries a fleet planner's tasking")
    ap.add_argument("--no-check", action="store_true", help="skip the Health/Check phases")
    args = ap.parse_args()
    client = Client(args.target)
    wait_serving(client, None)
    for health in (False,) if args.no_check else (False, True):
        for phase, rate in ((f"{args.rate_hz:g} Hz", args.rate_hz), ("flat out", 0.0)):
            rtt, server, modes = run(
                client, f"paced-{phase}", args.ticks, rate, health, args.attention, args.tasking
            )
            cells = " | ".join(f"{percentile(rtt, p):.2f}" for p in (0.5, 0.9, 0.99, 0.999))
            compute = f"{percentile(server, 0.5):.2f}" if server else "—"
            print(
                f"| {args.label} | {'Check ' if health else ''}{phase} | {len(rtt)} | {cells} | "
                f"{rtt[-1]:.2f} | {compute} | {modes} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
