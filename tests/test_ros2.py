"""A ROS 2 robot in the fleet, on 127.0.0.1 (docs/ros2.md): ``voa nav2-sim`` speaks rmw_zenoh
(CDR ``nav_msgs/msg/Path`` and ``PoseWithCovarianceStamped`` with rmw_zenoh's attachment on
its distro's type-hash keys, liveliness tokens of its node), ``voa ros2-adapter`` turns it into
our plans and beliefs, and the coordinator decides for it beside a native robot: the drone
flies a localization, the assist reaches the robot as an ``initialpose`` it decodes, and its
estimate resets.  Malformed CDR, a wrong type hash, a missing attachment and a covariance that
is not PSD are rejected and counted; the robot killed goes offline within 3 s."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from processes import Fleet, free_port, voa, wait_for

from robots.ros2.attachment import decode_attachment, encode_attachment
from robots.ros2.keys import topic_key
from robots.ros2.messages import decode_pose, encode_pose

POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TIME_SCALE = "10"
#: Out and back along y = 25 near the drone's home (map origin), 1 m steps at 0.5 m/s.
NAV_WAYPOINTS = "10,25,60,25,10,25,60,25"


def adapter_config(tmp: Path) -> Path:
    doc = {
        "robots": [
            {
                "id": "nav1",
                "namespace": "/nav1",
                "domain": 0,
                "distro": "jazzy",
                "node": "amcl",
                "step_length": 1.0,
                "speed": 0.5,
                "q": [0.2, 0.0, 0.2],
                "progress_tolerance_m": 1.5,
            },
            {  # a Humble robot: its keys carry TypeHashNotSupported
                "id": "nav2",
                "namespace": "nav2",
                "distro": "humble",
                "step_length": 1.0,
                "speed": 0.5,
                "q": [0.2, 0.0, 0.2],
            },
        ]
    }
    path = tmp / "ros2.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def native_scenario(tmp: Path) -> Path:
    robot = {"id": "r1", "waypoints": [[10.0, 40.0], [70.0, 40.0]], "noise": {"delta_sigma": 0.2}}
    path = tmp / "r1.json"
    path.write_text(json.dumps({"map": "paper:0", "robots": [robot]}))
    return path


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_nav2_robot_is_decided_for_assisted_and_seen_gone(tmp_path: Path) -> None:
    fleet = Fleet(tmp_path, "test/ros2")
    mport = free_port()
    got: list[tuple[bytes, bytes | None]] = []
    status: list[dict[str, Any]] = []
    lock = threading.Lock()
    initialpose_key = topic_key(0, "/nav1/initialpose", POSE, "jazzy")
    pose_key = topic_key(0, "/nav1/amcl_pose", POSE, "jazzy")
    with fleet.router(), fleet.session() as bus:

        def on_initialpose(sample: Any) -> None:
            att = sample.attachment
            with lock:
                got.append((sample.payload.to_bytes(), None if att is None else att.to_bytes()))

        def on_status(sample: Any) -> None:
            with lock:
                status.append(json.loads(sample.payload.to_bytes()))

        bus.subscribe(initialpose_key, on_initialpose)
        bus.subscribe(f"{fleet.keys.fleet}/adapters/ros2", on_status)
        with (
            voa(
                "drone-sim",
                *("--mavlink", f"tcpin:127.0.0.1:{mport}", "--time-scale", TIME_SCALE),
                log=tmp_path / "drone.log",
            ),
            fleet.coordinator(
                tmp_path / "voa.db",
                VOA_MAVLINK=f"tcp:127.0.0.1:{mport}",
                VOA_KINDS="localization",
            ) as (_, api),
            voa(
                "ros2-adapter",
                *("--config", str(adapter_config(tmp_path)), "--status-interval", "0.5"),
                *("--connect", fleet.endpoint, "--fleet", fleet.fleet),
                log=tmp_path / "adapter.log",
            ),
            voa(
                "robot",
                *("--scenario", str(native_scenario(tmp_path)), "--time-scale", TIME_SCALE),
                *("--connect", fleet.endpoint, "--fleet", fleet.fleet),
                log=tmp_path / "robot.log",
            ),
        ):
            nav = voa(
                "nav2-sim",
                *("--robot-id", "nav1", "--namespace", "/nav1", "--waypoints", NAV_WAYPOINTS),
                *("--time-scale", TIME_SCALE, "--rate", "10"),
                *("--connect", fleet.endpoint, "--fleet", fleet.fleet),
                log=tmp_path / "nav2.log",
            )
            proc = nav.__enter__()
            humble = voa(
                "nav2-sim",
                *("--robot-id", "nav2", "--namespace", "/nav2", "--distro", "humble"),
                *("--waypoints", "30,80,90,80", "--time-scale", TIME_SCALE),
                *("--connect", fleet.endpoint, "--fleet", fleet.fleet),
                log=tmp_path / "nav2-humble.log",
            )
            humble.__enter__()
            try:
                # The ROS robot is in the fleet: online, with the plan its Nav2 path gives.
                robot = wait_for(
                    lambda: (
                        (r := api.get("/robots/nav1")).status_code == 200
                        and r.json()["online"]
                        and r.json()["plan"] is not None
                        and r.json()
                    ),
                    30,
                    "nav1 online in the coordinator",
                )
                assert robot["plan"]["plan_id"].startswith("ros-")
                assert robot["plan"]["step_length"] == 1.0
                # The Humble robot too, its beliefs moving along its plan.
                wait_for(
                    lambda: (
                        (r := api.get("/robots/nav2").json()).get("online")
                        and (r.get("belief") or {}).get("step", 0) >= 2
                    ),
                    30,
                    "nav2 (humble) online and moving",
                )
                # Decided for, beside the native robot; the localization flown and delivered.
                done = wait_for(
                    lambda: [
                        d
                        for d in api.get("/decisions", params={"robot": "nav1"}).json()["items"]
                        if d["status"] == "completed"
                    ],
                    90,
                    "a completed decision for nav1",
                )
                assert done[0]["kind"] == "localization"
                with lock:
                    assert got, "no initialpose reached the robot's topic"
                    payload, att = got[0]
                assert att is not None and len(att) == 33
                decode_attachment(att)
                pose = decode_pose(payload, "jazzy")
                assert np.isfinite([pose.x, pose.y]).all() and pose.frame_id == "map"
                assert np.allclose(pose.cov_xy, 0.0)  # localization: an exact fix
                assert "initialpose" in (tmp_path / "nav2.log").read_text()
                # The native robot beside it is scored by the same service.
                native = api.get("/robots/r1")
                assert native.status_code == 200 and native.json()["online"], native.text

                # Bad input on the robot's pose topic: each rejected and counted.
                good = encode_pose(20.0, 25.0, 0.0, [[0.1, 0.0], [0.0, 0.1]], "map", 1, "jazzy")
                not_psd = encode_pose(20.0, 25.0, 0.0, [[1.0, 2.0], [2.0, 1.0]], "map", 1, "jazzy")
                att = encode_attachment(1, time.time_ns(), bytes(16))
                wrong_hash = pose_key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
                bus.session.put(pose_key, b"\x00\x01\x00\x00garbage", attachment=att)
                bus.session.put(wrong_hash, good, attachment=att)
                bus.session.put(pose_key, good)  # no attachment
                bus.session.put(pose_key, not_psd, attachment=att)

                def counted() -> dict[str, int] | None:
                    with lock:
                        last = status[-1] if status else None
                    if last is None:
                        return None
                    rejected = last["robots"]["nav1"]["rejected"]
                    want = ("pose/malformed", "pose/type_hash", "pose/attachment", "pose/non_psd")
                    return rejected if all(rejected.get(k, 0) >= 1 for k in want) else None

                wait_for(counted, 10, "the four rejections counted")
                assert api.get("/robots/nav1").json()["online"]

                # Killed: offline within 3 s.
                proc.send_signal(signal.SIGKILL)
                proc.wait(10)
                t0 = time.monotonic()
                wait_for(lambda: not api.get("/robots/nav1").json()["online"], 3.0, "offline")
                assert time.monotonic() - t0 <= 3.0
            finally:
                humble.__exit__(None, None, None)
                nav.__exit__(None, None, None)
