"""The whole daemon as a ROS 2 node: ``skynav run --simulate`` with a configuration whose
``[zenoh]`` makes it a client of a router (standing in for rmw_zenohd) and whose ``[ros2]`` is
enabled; a ROS 2 peer written from rmw_zenoh's design document (ros2_testkit) on the same router
finds the node, and receives odometry at the fixed rate, diagnostics and the map."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import pytest
from ros2_testkit import Ros2Peer, ros_node_session, router_session
from skynav import config
from skynav.hil.rig import SimRig
from skynav.hil.rover_sim import SimConfig
from skynav.hil.simulate import simulated_config, zenoh_line
from skynav.supervisor import Supervisor
from zenoh_testkit import free_port


def _config(tmp_path: Path, rig: SimRig, port: int) -> config.Config:
    file_cfg = config.from_dict({
        "zenoh": {"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"], "listen": []},
        "ros2": {"enabled": True, "domain_id": 3, "namespace": "/sim"},
    })
    return simulated_config(file_cfg, rig, tmp_path / "sim")


def test_the_simulated_run_keeps_the_files_zenoh_and_ros2(tmp_path: Path) -> None:
    rig = SimRig(SimConfig(seed=4, laps=1, side_m=20.0), tmp_path / "sim")
    cfg = _config(tmp_path, rig, 7999)
    assert cfg["zenoh"]["connect"] == ["tcp/127.0.0.1:7999"] and cfg["zenoh"]["mode"] == "client"
    assert cfg["ros2"]["enabled"] and cfg["ros2"]["namespace"] == "/sim"
    assert "connecting to tcp/127.0.0.1:7999" in zenoh_line(cfg)
    plain = simulated_config(config.from_dict({}), rig, tmp_path / "sim")
    assert plain["zenoh"]["listen"] == [f"tcp/127.0.0.1:{rig.zenoh_port}"]
    assert f"listening on tcp/127.0.0.1:{rig.zenoh_port}" in zenoh_line(plain)
    assert "key id" not in zenoh_line(plain) and "unsigned" in zenoh_line(plain)


def test_ros2_needs_zenoh() -> None:
    from skynav import registry

    cfg = config.from_dict({"zenoh": {"enabled": False}, "ros2": {"enabled": True}})
    with pytest.raises(config.ConfigError, match=r"\[ros2\] enabled needs \[zenoh\] enabled"):
        registry.check(cfg, simulated=False)


@pytest.mark.slow
def test_the_daemon_is_a_ros2_node(tmp_path: Path) -> None:
    port = free_port()
    router = router_session(port)
    rig = SimRig(SimConfig(seed=4, laps=1, side_m=20.0), tmp_path / "sim")
    cfg = _config(tmp_path, rig, port)
    peer = Ros2Peer(ros_node_session(port), domain_id=3)
    seen: dict[str, list] = {}

    async def scenario() -> None:
        sup = Supervisor(cfg, duration_s=14.0, simulator=rig)
        task = asyncio.create_task(sup.run())
        entities: list = []
        while not task.done():  # until the node's publishers are in the graph (after warm-up)
            await asyncio.sleep(0.1)
            entities = await asyncio.to_thread(peer.graph, 0.5)
            if sum(e.kind == "MP" for e in entities) >= 6:
                break
        seen["entities"] = entities
        for entity in entities:
            if entity.kind == "MP":
                peer.subscribe(entity)
        await task

    rig.start()
    try:
        asyncio.run(scenario())
    finally:
        rig.stop()
        peer.close()
        peer.session.close()
        router.close()

    nodes = [(e.namespace, e.node_name) for e in seen["entities"] if e.kind == "NN"]
    assert nodes == [("/sim", "skynav")]
    assert peer.errors == []
    odom = peer.messages("/sim/skynav/odom")
    diagnostics = peer.messages("/diagnostics")
    markers = peer.messages("/sim/skynav/map")
    print(f"\n[ros2] {len(odom)} odometry, {len(peer.messages('/sim/skynav/imu'))} imu, "
          f"{len(diagnostics)} diagnostics, {len(markers)} map samples")
    assert len(odom) > 50 and diagnostics and markers
    # the odometry's yaw is the published heading turned to ENU: finite, a unit quaternion
    q = odom[-1].message.pose.pose.orientation
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0, rel_tol=1e-9)
    assert [r.sequence for r in odom] == list(range(odom[0].sequence,
                                                    odom[0].sequence + len(odom)))
    assert markers[-1].message.markers[0].points  # nodes were mapped
