#!/usr/bin/env python3
"""Reads a run's DIR/run.mcap with the official `mcap` reader (and `mcap-protobuf-support`
to decode the foxglove protobuf messages) and checks it against the run's own files:
the channel list and schemas, the message counts per scan (each replica's particles at
every scan, their weights summing to 1), and that every AUV's position in the /scene
channel equals its row of scans.csv. Prints a JSON summary of the recording
(channels with their schemas, message counts per topic and scan) for the caller to compare
with another run's. /log is summarised apart: the run's events (the same in `run` and
`launch`: a digest) and the nodes' own lines (`launch` only: per node, its count and the
scans it logged at), every line stamped with its log time, within the run.

Usage: read_mcap.py RUN_DIR   (exit 0: checks passed; 1: a check failed; 2: missing package)
"""

import csv
import hashlib
import re
import json
import struct
import sys
import tomllib
from collections import defaultdict
from pathlib import Path

try:
    from mcap.decoder import DecoderFactory as McapDecoderFactory
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
except ImportError as e:
    print(
        f"read_mcap.py: the Python packages mcap and mcap-protobuf-support are needed ({e}); "
        "install them with: pip install --user mcap mcap-protobuf-support",
        file=sys.stderr,
    )
    sys.exit(2)


class JsonDecoderFactory(McapDecoderFactory):
    """The JSON channels (/presence, /declaration, /links, /link_counts) decode as JSON."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def fail(message):
    print(f"read_mcap.py: {message}", file=sys.stderr)
    sys.exit(1)


def check_link_counts(body, scan, previous):
    """One /link_counts message: its scan, each link's sent = delivered + blocked, the total
    the sum of the links, and no counter smaller than at the scan before (cumulative)."""
    if body["scan"] != scan:
        fail(f"/link_counts says scan {body['scan']} at the time of scan {scan}")
    names = ("sent", "delivered", "blocked", "dropped")
    total = {n: 0 for n in names}
    for link, c in body["links"].items():
        if c["sent"] != c["delivered"] + c["blocked"] or c["dropped"] > c["blocked"]:
            fail(f"/link_counts link {link} at scan {scan}: {c}")
        for n in names:
            total[n] += c[n]
            if c[n] < previous.get(link, {}).get(n, 0):
                fail(f"/link_counts link {link} {n} went down at scan {scan}: {c}")
    if body["total"] != total:
        fail(f"/link_counts total at scan {scan}: {body['total']}, links sum to {total}")


# The nodes' names; every other name on /log is one of the run's events.
NODE_NAME = re.compile(r"^(source|world|channel|recorder|auv-\d+|modem-\d+)$")


def main(run_dir):
    run_dir = Path(run_dir)
    scenario = tomllib.loads((run_dir / "scenario.toml").read_text())
    fleet = len(scenario["auv"])
    period_ns = scenario["target"]["scan_period_s"] * 1e9
    snapshot_scans = set(scenario.get("report", {}).get("snapshot_scans", []))
    per_scan = scenario.get("recording", {}).get("particles_per_scan", 0)
    rows = defaultdict(dict)
    with open(run_dir / "scans.csv", newline="") as f:
        for row in csv.DictReader(f):
            rows[int(row["scan"])][int(row["auv"])] = (float(row["auv_x"]), float(row["auv_y"]))
    if not rows:
        fail(f"{run_dir}/scans.csv has no rows")

    protobuf = {
        "/scene": "foxglove.SceneUpdate",
        "/estimates": "foxglove.SceneUpdate",
        "/contacts": "foxglove.SceneUpdate",
        "/auv0/pd_map": "foxglove.Grid",
        "/log": "foxglove.Log",
    }
    for i in range(fleet):
        protobuf[f"/auv{i}/track"] = "foxglove.PosesInFrame"
        protobuf[f"/auv{i}/plan"] = "foxglove.PosesInFrame"
        protobuf[f"/auv{i}/particles"] = "foxglove.PointCloud"
    json_channels = {
        "/presence": "auvnet.Presence",
        "/declaration": "auvnet.Declaration",
        "/links": "auvnet.Links",
        "/link_counts": "auvnet.LinkCounts",
    }

    with open(run_dir / "run.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        if summary is None:
            fail("run.mcap has no summary section (not closed?)")
        channels = {}
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            if schema is None:
                fail(f"channel {channel.topic} has no schema")
            channels[channel.topic] = (schema.name, schema.encoding, channel.message_encoding)
        expected = {t: (n, "protobuf", "protobuf") for t, n in protobuf.items()}
        expected.update({t: (n, "jsonschema", "json") for t, n in json_channels.items()})
        # Channels are written when first logged: /auv{i}/plan only for planning
        # strategies, /links and /link_counts only with link counts, /log only with events.
        optional = {t for t in expected if t.endswith("/plan")} | {"/links", "/link_counts", "/log"}
        for topic, want in expected.items():
            got = channels.get(topic)
            if got is None and topic not in optional:
                fail(f"channel {topic} missing; channels: {sorted(channels)}")
            if got is not None and got != want:
                fail(f"channel {topic}: schema/encoding {got}, expected {want}")
        extra = set(channels) - set(expected)
        if extra:
            fail(f"unexpected channels {sorted(extra)}")

        counts = defaultdict(lambda: defaultdict(int))
        scene_positions = {}
        # (scan, auv) -> points of the particle cloud and their total weight.
        clouds = {}
        bytes_per_scan = defaultdict(int)
        # The particle messages' bytes per replica, for comparing two runs' clouds.
        particle_digests = defaultdict(hashlib.sha256)
        link_counts_digest = hashlib.sha256()
        # The previous scan's /link_counts links, to check that the counters only grow.
        previous_links = {}
        last_link_total = None
        last_scan = max(rows)
        events_digest = hashlib.sha256()
        node_lines = defaultdict(int)
        node_scans = defaultdict(set)
        event_names = defaultdict(int)
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            scan = round(message.log_time / period_ns)
            if abs(message.log_time - scan * period_ns) > 1e3:
                fail(f"{channel.topic}: log time {message.log_time} ns is not a scan time")
            bytes_per_scan[scan] += len(message.data)
            if channel.topic == "/log":
                stamp = decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos
                if stamp != message.log_time:
                    fail(f"/log line stamped {stamp} ns logged at {message.log_time} ns")
                if not 0 <= scan <= last_scan:
                    fail(f"/log line at scan {scan}, outside the run's 0..{last_scan}: {decoded.message!r}")
                if not decoded.name or not decoded.message:
                    fail(f"/log line without a name or message at scan {scan}")
                if NODE_NAME.match(decoded.name):
                    node_lines[decoded.name] += 1
                    node_scans[decoded.name].add(scan)
                else:
                    event_names[decoded.name] += 1
                    events_digest.update(
                        f"{message.log_time} {decoded.level} {decoded.name} {decoded.message}\n".encode()
                    )
                continue
            counts[channel.topic][scan] += 1
            if channel.topic == "/scene":
                for entity in decoded.entities:
                    if entity.frame_id != "world":
                        fail(f"/scene entity {entity.id} in frame {entity.frame_id!r}")
                    if entity.id.startswith("auv"):
                        if not entity.arrows or not entity.texts:
                            fail(f"/scene entity {entity.id} at scan {scan} lacks arrow or label")
                        p = entity.spheres[0].pose.position
                        scene_positions[(scan, int(entity.id[3:]))] = (p.x, p.y)
            if channel.topic.endswith("/particles"):
                names = [field.name for field in decoded.fields]
                if names != ["x", "y", "z", "weight"]:
                    fail(f"{channel.topic}: fields {names}")
                if decoded.point_stride != 16 or len(decoded.data) % 16:
                    fail(f"{channel.topic}: stride {decoded.point_stride}, {len(decoded.data)} bytes")
                weights = [
                    struct.unpack_from("<f", decoded.data, offset + 12)[0]
                    for offset in range(0, len(decoded.data), 16)
                ]
                auv = int(channel.topic.split("/")[1][3:])
                clouds[(scan, auv)] = (len(weights), sum(weights))
                particle_digests[channel.topic].update(message.data)
            if channel.topic == "/link_counts":
                link_counts_digest.update(message.data)
                check_link_counts(decoded, scan, previous_links)
                previous_links = decoded["links"]
                last_link_total = decoded["total"]
            if channel.topic == "/presence":
                body = decoded
                if body["scan"] != scan:
                    fail(f"/presence says scan {body['scan']} at the time of scan {scan}")

    for scan, auvs in rows.items():
        for topic in ["/scene", "/estimates", "/contacts", "/presence", "/declaration"]:
            if counts[topic][scan] != 1:
                fail(f"{topic}: {counts[topic][scan]} messages at scan {scan}, expected 1")
        for auv, (x, y) in auvs.items():
            if counts[f"/auv{auv}/track"][scan] != 1:
                fail(f"/auv{auv}/track: {counts[f'/auv{auv}/track'][scan]} messages at scan {scan}")
            got = scene_positions.get((scan, auv))
            if got is None:
                fail(f"/scene has no AUV {auv} at scan {scan}")
            # scans.csv prints positions to the centimetre.
            if abs(got[0] - x) > 0.006 or abs(got[1] - y) > 0.006:
                fail(f"/scene AUV {auv} at scan {scan}: {got}, scans.csv ({x}, {y})")
        # Every replica's particles at every scan: the snapshot's sample at the snapshot
        # scans, a cloud of at most particles_per_scan points by weight at the others.
        want = len(auvs) if scan in snapshot_scans or per_scan > 0 else 0
        got = sum(counts[f"/auv{a}/particles"][scan] for a in range(fleet))
        if got != want:
            fail(f"particles: {got} clouds at scan {scan}, expected {want}")
        for auv in auvs:
            cloud = clouds.get((scan, auv))
            if cloud is None:
                continue
            points, total = cloud
            if points == 0 or abs(total - 1.0) > 1e-3:
                fail(f"/auv{auv}/particles at scan {scan}: {points} points of total weight {total}")
            if scan not in snapshot_scans and points > per_scan:
                fail(f"/auv{auv}/particles at scan {scan}: {points} points, more than {per_scan}")
        want = 1 if scan in snapshot_scans and 0 in auvs else 0
        if counts["/auv0/pd_map"][scan] != want:
            fail(f"/auv0/pd_map: {counts['/auv0/pd_map'][scan]} at scan {scan}, expected {want}")
    # The link counters: one message at every scan, when there are any.
    if "/link_counts" in channels:
        for scan in rows:
            if counts["/link_counts"][scan] != 1:
                fail(f"/link_counts: {counts['/link_counts'][scan]} messages at scan {scan}, expected 1")
    stray = {s for c in counts.values() for s in c} - set(rows)
    if stray:
        fail(f"messages at scans {sorted(stray)} that scans.csv lacks")

    print(
        json.dumps(
            {
                "channels": {t: list(v) for t, v in sorted(channels.items())},
                "counts": {t: {str(s): n for s, n in sorted(c.items())} for t, c in sorted(counts.items())},
                "scene_auv_positions": len(scene_positions),
                "clouds": len(clouds),
                "particle_digests": {t: d.hexdigest() for t, d in sorted(particle_digests.items())},
                "link_counts": sum(counts["/link_counts"].values()),
                "link_counts_digest": link_counts_digest.hexdigest(),
                "link_counts_last_total": last_link_total,
                "mean_bytes_per_scan": sum(bytes_per_scan.values()) / len(rows),
                "log": {
                    "events": dict(sorted(event_names.items())),
                    "events_digest": events_digest.hexdigest(),
                    "node_lines": dict(sorted(node_lines.items())),
                    "node_scans": {n: sorted(s) for n, s in sorted(node_scans.items())},
                },
            },
            sort_keys=True,
        )
    )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        fail("usage: read_mcap.py RUN_DIR")
    main(sys.argv[1])
