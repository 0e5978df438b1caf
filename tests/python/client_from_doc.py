"""A ground client written from docs/protocol.md alone (Python, cbor2 + eclipse-zenoh).

Connects to the link's ground side, sends a signed risk-settings command and a forged
one (signed with keys that are not the mission's), waits for the rover's answers on the
downlink, acknowledging every downlink bundle, and for the link's report on the forged
one. Prints one JSON line with what it saw; exits non-zero on a time-out.

usage: client_from_doc.py ENDPOINT MISSION KEYFILE EPOCH_MS TIME_SCALE
"""
import hashlib
import hmac
import json
import os
import struct
import sys
import time

import cbor2
import zenoh


def signing_input(env):
    s, k, body = env["sender"].encode(), env["kind"].encode(), env["body"]
    return (b"rgd-envelope-v1" + struct.pack(">H", env["v"]) + env["id"] + struct.pack(">Q", env["seq"])
            + bytes([len(s)]) + s + struct.pack(">d", env["t"]) + bytes([env["prio"]])
            + struct.pack(">d", env["life"]) + bytes([len(k)]) + k + struct.pack(">I", len(body)) + body)


def seal(key, seq, t, kind, payload, sender="ground", prio=0, life=86400.0, hop_key=None):
    env = {"v": 1, "id": os.urandom(16), "seq": seq, "sender": sender, "t": t, "prio": prio,
           "life": life, "kind": kind, "body": cbor2.dumps(payload), "tag": b""}
    env["tag"] = hmac.new(key, signing_input(env), hashlib.sha256).digest()
    if hop_key is not None:
        env["hop"] = hmac.new(hop_key, b"rgd-hop-v1" + signing_input(env), hashlib.sha256).digest()
    return env["id"], cbor2.dumps(env)


def load_keys(path):
    keys = {}
    for line in open(path):
        line = line.strip()
        if line and not line.startswith("#"):
            name, value = line.split("=", 1)
            keys[name.strip()] = bytes.fromhex(value.strip())
    return keys["command"], keys["hop"]


def main():
    endpoint, mission, keyfile, epoch_ms, scale = sys.argv[1:6]
    key, hop_key = load_keys(keyfile)
    now = lambda: (time.time() * 1000 - float(epoch_ms)) / 1000 * float(scale)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    session = zenoh.open(conf)
    root = f"rgd/{mission}/rover"  # the default rover name (docs/protocol.md)
    answers = {}
    hop = session.declare_publisher(f"{root}/hop_ack/downlink")

    def on_downlink(sample):
        env = cbor2.loads(bytes(sample.payload.to_bytes()))
        if not hmac.compare_digest(env["tag"], hmac.new(key, signing_input(env), hashlib.sha256).digest()):
            return
        _, ack = seal(hop_key, 0, now(), "hop_ack", {"ids": [env["id"]]})
        hop.put(ack)
        if env["kind"] == "ack":
            body = cbor2.loads(env["body"])
            if body["command_id"] is not None:
                answers.setdefault(bytes(body["command_id"]).hex(), []).append(body["status"])

    reports = {}

    def on_report(sample):
        env = cbor2.loads(bytes(sample.payload.to_bytes()))
        if not hmac.compare_digest(env["tag"], hmac.new(hop_key, signing_input(env), hashlib.sha256).digest()):
            return
        body = cbor2.loads(env["body"])
        reports.setdefault(bytes(body["bundle_id"]).hex(), []).append(body["event"])

    session.declare_subscriber(f"{root}/downlink", on_downlink)
    session.declare_subscriber(f"{root}/link/report", on_report)
    up = session.declare_publisher(f"{root}/uplink")
    settings = {"type": "risk_settings", "settings": {"gamma": 0.25, "alpha": 0.8, "samples": 16,
                "guidance": {"method": "classifier", "eta": 3.0}}}
    good_id, good = seal(key, 1, now(), "command", settings, hop_key=hop_key)
    bad_id, bad = seal(os.urandom(32), 2, now(), "command", settings, hop_key=os.urandom(32))
    deadline = time.time() + 20
    while time.time() < deadline:
        # Re-offer until the link answers (it deduplicates by id).
        if not any(e["event"] == "custody_accepted" for e in reports.get(good_id.hex(), [])):
            up.put(good)
        if bad_id.hex() not in reports:
            up.put(bad)
        good_done = any(s["status"] == "applied" for s in answers.get(good_id.hex(), []))
        if good_done and bad_id.hex() in reports:
            break
        time.sleep(0.3)
    print(json.dumps({"good": answers.get(good_id.hex(), []), "bad": reports.get(bad_id.hex(), []),
                      "bad_answers": answers.get(bad_id.hex(), [])}))
    session.close()
    ok = good_id.hex() in answers and bad_id.hex() in reports
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
