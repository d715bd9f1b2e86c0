"""Reads an MCAP file written by `sim-client record` with the independent
Python `mcap` reader and `mcap-protobuf-support` decoding (schemas built from
the file's own FileDescriptorSets), and checks what a trainer and Foxglove
rely on: the channels and exact schema names (foxglove.SceneUpdate included),
protobuf encoding, decodable messages, per-episode counts and content.

Usage: check_mcap.py FILE.mcap --episodes N --controller NAME
Exit status 0 when every check passes; prints a short report either way.
"""

import argparse
import sys
from collections import Counter, defaultdict

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

CHANNELS = {
    "/picket/episode": "picket.sim.v1.EpisodeStart",
    "/picket/observation": "picket.policy.v1.ActRequest",
    "/picket/action": "picket.policy.v1.ActResponse",
    "/picket/step": "picket.sim.v1.Step",
    "/picket/truth": "picket.sim.v1.WorldTruth",
    "/picket/episode_end": "picket.sim.v1.EpisodeEnd",
    "/scene": "foxglove.SceneUpdate",
}


class Failed(Exception):
    pass


def check(cond, what):
    if not cond:
        raise Failed(what)


def run(path, episodes, controller):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        check(summary is not None, "the file has a summary section")
        topics = {}
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            check(ch.message_encoding == "protobuf", f"{ch.topic}: message encoding protobuf")
            check(schema.encoding == "protobuf", f"{ch.topic}: schema encoding protobuf")
            topics[ch.topic] = schema.name
        check(topics == CHANNELS, f"channels and schema names: {topics}")
        meta = list(reader.iter_metadata())
        check(any(m.name == "picket.recording" for m in meta), "a picket.recording metadata record")

        counts = Counter()
        per_episode = defaultdict(Counter)
        starts, ends = [], []
        current = None
        last_tick = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            topic = channel.topic
            counts[topic] += 1
            check(decoded.DESCRIPTOR.full_name == CHANNELS[topic],
                  f"{topic} decodes as {CHANNELS[topic]}, not {decoded.DESCRIPTOR.full_name}")
            if topic == "/picket/episode":
                current = decoded.episode_id
                starts.append(decoded)
                check(decoded.num_escorts > 0 and decoded.num_attackers > 0, "boats in the episode")
                check(len(decoded.hvu_path) >= 2, "an HVU route")
                check(decoded.sensors.radar_range_m > decoded.sensors.optical_range_m > 0,
                      "sensor ranges")
                check(decoded.controller == controller, f"controller {decoded.controller}")
                last_tick = {}
                continue
            check(current is not None, f"{topic} after an episode start")
            per_episode[current][topic] += 1
            if topic == "/picket/observation":
                check(decoded.episode_id == current, "observation episode id")
                check(decoded.swarm_id == starts[-1].swarm_id, "observation swarm id")
                check(len(decoded.escorts) == starts[-1].num_escorts, "one observation per escort")
                check(decoded.hvu.HasField("position"), "HVU state")
                prev = last_tick.get(topic, -1)
                check(decoded.tick == prev + 1, f"observation ticks consecutive ({prev} -> {decoded.tick})")
                last_tick[topic] = decoded.tick
            elif topic == "/picket/action":
                check(len(decoded.actions) == starts[-1].num_escorts, "one action per escort")
                check(decoded.model_version != "", "every action has a model version")
                for a in decoded.actions:
                    check(-1.0 <= a.thrust <= 1.0 and -1.0 <= a.rudder <= 1.0, "actions in [-1, 1]")
            elif topic == "/picket/step":
                check(decoded.episode_id == current, "step episode id")
                check(decoded.HasField("components") and decoded.HasField("events"),
                      "reward components and events")
            elif topic == "/picket/truth":
                check(len(decoded.escorts) == starts[-1].num_escorts, "truth escorts")
                check(len(decoded.attackers) == starts[-1].num_attackers, "truth attackers")
            elif topic == "/scene":
                for e in decoded.entities:
                    check(e.frame_id == "world", "scene entities in the world frame")
                    check(e.id != "", "scene entity ids")
            elif topic == "/picket/episode_end":
                ends.append(decoded)
                current = None

    check(len(starts) == episodes, f"{episodes} episodes, found {len(starts)}")
    check(len(ends) == episodes, f"{episodes} episode ends, found {len(ends)}")
    for start, end in zip(starts, ends):
        c = per_episode[start.episode_id]
        steps = end.steps
        check(steps > 0, "steps")
        check(c["/picket/step"] == steps, f"{start.episode_id}: {c['/picket/step']} steps != {steps}")
        check(c["/picket/action"] == steps, f"{start.episode_id}: actions")
        check(c["/picket/observation"] == steps + 1, f"{start.episode_id}: observations")
        check(c["/picket/truth"] == steps + 1, f"{start.episode_id}: truth")
        check(c["/scene"] == steps + 2, f"{start.episode_id}: scene updates")
        check(end.outcome != 0, f"{start.episode_id}: an outcome")
        check(len(end.model_versions) >= 1, f"{start.episode_id}: model versions")

    print(f"{path}: {len(starts)} episodes, controller {controller}")
    for topic, name in CHANNELS.items():
        print(f"  {topic:22s} {name:30s} {counts[topic]:6d} messages")
    for start, end in zip(starts, ends):
        outcome = end.DESCRIPTOR.fields_by_name["outcome"].enum_type.values_by_number[end.outcome].name
        print(f"  episode {start.episode_id}: {end.steps} steps, {outcome}, "
              f"damage {end.damage:.1f}, neutralized {end.neutralized}/{end.attackers}, "
              f"versions {list(end.model_versions)}")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("file")
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--controller", required=True)
    a = p.parse_args()
    try:
        run(a.file, a.episodes, a.controller)
    except Failed as e:
        print(f"FAILED: {a.file}: {e}")
        return 1
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
