"""A ground client written from docs/protocol.md alone (Python, cbor2 + eclipse-zenoh).

Connects to the link's ground side, sends a signed risk-settings command and a forged
one, and waits for the rover's answers on the downlink, acknowledging every downlink
bundle. Prints one JSON line with what it saw; exits non-zero on a time-out.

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


def seal(key, seq, t, kind, payload, sender="ground", prio=0, life=86400.0):
    env = {"v": 1, "id": os.urandom(16), "seq": seq, "sender": sender, "t": t, "prio": prio,
           "life": life, "kind": kind, "body": cbor2.dumps(payload), "tag": b""}
    env["tag"] = hmac.new(key, signing_input(env), hashlib.sha256).digest()
    return env["id"], cbor2.dumps(env)


def main():
    endpoint, mission, keyfile, epoch_ms, scale = sys.argv[1:6]
    key = bytes.fromhex(open(keyfile).read().strip())
    now = lambda: (time.time() * 1000 - float(epoch_ms)) / 1000 * float(scale)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    session = zenoh.open(conf)
    root = f"rgd/{mission}"
    answers = {}
    hop = session.declare_publisher(f"{root}/hop_ack/downlink")

    def on_downlink(sample):
        env = cbor2.loads(bytes(sample.payload.to_bytes()))
        if not hmac.compare_digest(env["tag"], hmac.new(key, signing_input(env), hashlib.sha256).digest()):
            return
        _, ack = seal(key, 0, now(), "hop_ack", {"ids": [env["id"]]})
        hop.put(ack)
        if env["kind"] == "ack":
            body = cbor2.loads(env["body"])
            if body["command_id"] is not None:
                answers.setdefault(bytes(body["command_id"]).hex(), []).append(body["status"])

    session.declare_subscriber(f"{root}/downlink", on_downlink)
    up = session.declare_publisher(f"{root}/uplink")
    settings = {"type": "risk_settings", "settings": {"gamma": 0.25, "alpha": 0.8, "samples": 16,
                "guidance": {"method": "classifier", "eta": 3.0}}}
    good_id, good = seal(key, 1, now(), "command", settings)
    bad_id, bad = seal(os.urandom(32), 2, now(), "command", settings)
    deadline = time.time() + 20
    while time.time() < deadline:
        # Re-offer until answered (the link deduplicates by id).
        if good_id.hex() not in answers:
            up.put(good)
        if bad_id.hex() not in answers:
            up.put(bad)
        good_done = any(s["status"] == "applied" for s in answers.get(good_id.hex(), []))
        if good_done and bad_id.hex() in answers:
            break
        time.sleep(0.3)
    print(json.dumps({"good": answers.get(good_id.hex(), []), "bad": answers.get(bad_id.hex(), [])}))
    session.close()
    ok = good_id.hex() in answers and bad_id.hex() in answers
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
