"""A hostile publisher, written as an attacker on the same host would: plain ``zenoh`` and
payload bytes made beforehand (nothing of triax is imported). Run with ``python -I``.

    python -I attacker.py ENDPOINT PLAN.json [--auth USER:PASSWORD]

``PLAN.json`` is a list of ``{"key", "encoding", "payload_hex", "repeat", "interval_s"}``.
Exit 0 when every put was made, 3 when no session could be opened (refused by the router)."""

import json
import sys
import time

import zenoh


def main() -> int:
    endpoint, plan_file = sys.argv[1], sys.argv[2]
    conf = {"mode": "client", "connect": {"endpoints": [endpoint]},
            "scouting": {"multicast": {"enabled": False}}}
    if "--auth" in sys.argv:
        user, _, password = sys.argv[sys.argv.index("--auth") + 1].partition(":")
        conf["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    with open(plan_file) as fh:
        plan = json.load(fh)
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except zenoh.ZError as exc:
        print(f"attacker: no session: {exc}", flush=True)
        return 3
    time.sleep(0.5)  # our declarations reach the router
    for step in plan:
        payload = bytes.fromhex(step["payload_hex"])
        for _ in range(step.get("repeat", 1)):
            session.put(step["key"], payload, encoding=zenoh.Encoding(step["encoding"]))
            time.sleep(step.get("interval_s", 0.01))
    time.sleep(0.5)
    session.close()
    print("attacker: done", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
