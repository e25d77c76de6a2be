"""The minimal estimator peer of the soc-hil protocol (stock zenoh-python and msgpack only): the
floor `soc-hil bench` compares the real estimator with.

Subscribes ``soc-hil/RIG/plant/measurement`` (RIG: a rig name or a chunk pattern, '*' by
default) and answers every measurement in the subscriber callback itself (no queue, no thread
hand-off) with an estimate (soc 0.5, model "minimal", compute_us 0) on
``soc-hil/<rig>/estimator/estimate`` of the sample's rig; holds ``soc-hil/RIG/alive/estimator``.

  python bench/minimal_peer.py --rig 'fleet-*' --listen tcp/127.0.0.1:7448
"""

import argparse
import json
import signal
import threading

import msgpack
import zenoh

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--rig", default="*", help="rig name or chunk pattern (default '*')")
p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
p.add_argument("--ready-file", default=None, help="written once subscribed")
args = p.parse_args()

conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
for what in ("listen", "connect"):
    if getattr(args, what):
        conf.insert_json5(f"{what}/endpoints", json.dumps(getattr(args, what)))
session = zenoh.open(conf)
publishers: dict[str, zenoh.Publisher] = {}  # estimate key of a rig -> its publisher


def on_measurement(sample: zenoh.Sample) -> None:
    try:
        m = msgpack.unpackb(sample.payload.to_bytes())
        reply = {"v": 1, "type": "estimate", "seq": m["seq"], "time_s": m["time_s"], "soc": 0.5}
        reply.update(compute_us=0.0, model="minimal")
    except Exception:  # not a measurement: nothing to answer
        return
    key = str(sample.key_expr).rsplit("/", 2)[0] + "/estimator/estimate"
    pub = publishers.get(key)
    if pub is None:
        pub = publishers[key] = session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
    pub.put(msgpack.packb(reply))


# a '*' inside a chunk is '$*' in Zenoh's syntax ('fleet-*' -> 'fleet-$*')
rig = args.rig if args.rig == "*" or "$*" in args.rig else args.rig.replace("*", "$*")
sub = session.declare_subscriber(
    f"soc-hil/{rig}/plant/measurement", zenoh.handlers.Callback(on_measurement, indirect=False)
)
token = session.liveliness().declare_token(f"soc-hil/{rig}/alive/estimator")
if args.ready_file:
    with open(args.ready_file, "w") as f:
        f.write("ready\n")
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
signal.signal(signal.SIGINT, lambda *_: stop.set())
stop.wait()
session.close()
