"""Probe (not a test): does zenoh.ext advanced publisher/subscriber recover the episodes a publisher put while the
router-mode subscriber (the planner) was restarting? Run it a few times:

    for i in 1 2 3 4; do .venv/bin/python bench/bench_planner_advanced_pubsub_probe.py; done

With zenoh-python 1.10.2 on this machine about 1 run in 4 lost the whole outage window (history never fetched
after the restart), which is why the service uses its own replay queryable instead (see PROTOCOL.md).
"""

import json
import socket
import threading
import time

import zenoh
import zenoh.ext as ze


def port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


P = port()


def cfg(mode, listen=None, connect=None):
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    return c


ep = f"tcp/127.0.0.1:{P}"
got = set()
lock = threading.Lock()


def cb(s):
    with lock:
        got.add(int(bytes(s.payload.to_bytes()).decode()))


def start_service():
    s = zenoh.open(cfg("router", listen=[ep]))
    sub = ze.declare_advanced_subscriber(
        s,
        "hp/T/episodes",
        cb,
        history=ze.HistoryConfig(detect_late_publishers=True),
        recovery=ze.RecoveryConfig(heartbeat=True),
        subscriber_detection=True,
    )
    return s, sub


svc, sub = start_service()
c = zenoh.open(cfg("client", connect=[ep]))
pub = ze.declare_advanced_publisher(
    c,
    "hp/T/episodes",
    cache=ze.CacheConfig(max_samples=10000),
    sample_miss_detection=ze.MissDetectionConfig(heartbeat=0.2),
    publisher_detection=True,
)
c2 = zenoh.open(cfg("client", connect=[ep]))
stop = False
n = [0]


def run():
    while not stop:
        pub.put(str(n[0]).encode())
        n[0] += 1
        time.sleep(0.002)


t = threading.Thread(target=run)
t.start()
time.sleep(0.5)
c2.put("hp/T/episodes", b"-1")  # plain put
time.sleep(0.3)
print("before restart", len(got), n[0], -1 in got)
sub.undeclare()
svc.close()
print("closed at", n[0])
time.sleep(1.5)
svc, sub = start_service()
print("restarted at", n[0])
time.sleep(3)
stop = True
t.join()
time.sleep(1.5)
print("sent", n[0], "got", len(got), "missing", sorted(set(range(n[0])) - got)[:20], len(set(range(n[0])) - got))
c2.put("hp/T/episodes", b"-2")
time.sleep(0.5)
print("plain after restart", -2 in got)
m = sorted(set(range(n[0])) - got)
rs = []
for x in m:
    if rs and rs[-1][1] == x - 1:
        rs[-1][1] = x
    else:
        rs.append([x, x])
print("missing ranges", rs[:10])
