"""The one service skeleton (triax.flow.Service) on a real loopback bus: queue → drain → core in
order, stream ends acknowledged after what came before them, a failing core counted and not
fatal, the final report."""

from __future__ import annotations

import threading

from support import free_port, wait_for
from triax.schemas import ImuSample, ServiceHealth, codec, keys

from triax.bus import BusSettings, open_bus
from triax.flow import Service
from triax.health import HealthFields

RIG = "flow1"


class Echo(Service):
    """Takes the rig's IMU batches; fails on a batch whose first seq is 13."""

    name = "echo"

    def __init__(self, bus) -> None:
        super().__init__(bus, RIG, queue_samples=64, health_period_s=0.2)
        self.seen: list[int] = []
        self.ends: list[int] = []

    def setup(self) -> None:
        self.subscribe(ImuSample, keys.imu(RIG))

    def process(self, items: list) -> None:
        for _, batch in items:
            if int(batch.seq[0]) == 13:
                raise ValueError("unlucky")
            self.seen.extend(batch.seq.tolist())

    def on_end(self, key, end, taken) -> None:
        self.ends.append(len(self.seen))
        super().on_end(key, end, taken)

    def fields(self) -> HealthFields:
        return HealthFields(self.state, {"seen": len(self.seen)})


def _imu(seqs) -> codec.Columns:
    return codec.from_messages([ImuSample(rig=RIG, seq=s, t_device_ns=s, t_host_ns=s,
                                          gyr_rad_s=(0, 0, 0), acc_m_s2=(0, 0, -9.81),
                                          mag_gauss=(0.2, 0, 0.4)) for s in seqs])


def test_the_skeleton_drains_in_order_acknowledges_ends_and_survives_its_core():
    ep = f"tcp/127.0.0.1:{free_port()}"
    svc_bus = open_bus(BusSettings(listen=(ep,)))
    bus = open_bus(BusSettings(connect=(ep,)))
    health: list[ServiceHealth] = []
    sub = bus.subscribe(ServiceHealth, keys.health(RIG, "echo"), health.append)
    svc = Echo(svc_bus)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    try:
        assert wait_for(lambda: health and health[-1].state == "running", 10)
        pub = bus.publisher(ImuSample, keys.imu(RIG))
        assert pub.wait_matched(5)
        for start in range(0, 200, 10):  # more than the queue holds at once: the bus waits
            pub.put(_imu(range(start, start + 10)))
        pub.put(_imu([13]))  # the core fails on this one: counted, the service goes on
        assert wait_for(lambda: health[-1].counters.get("process_errors") == 1, 10)
        pub.put(_imu([500, 501]))
        pub.end(RIG)
        assert wait_for(lambda: svc.ends, 10)
        assert wait_for(lambda: health[-1].counters.get("eos_imu") == 502, 5)
    finally:
        svc.stop()
        th.join(10)
        assert wait_for(lambda: health and health[-1].state == "stopped", 5)
        sub.close()
        bus.close()
        svc_bus.close()
    assert svc.seen == [*range(200), 500, 501]  # in order, nothing lost
    assert svc.ends == [202]  # the end came after everything before it was processed
    last = health[-1].counters
    assert last["process_errors"] == 1 and last["seen"] == 202
    assert last["eos_imu_taken"] == 203 and last["in_imu"] == 203
    assert last["queued"] == 0
