"""The field radar's links: the SAPIENT TCP server the companion runs, the bridge's sender, the preflight line."""
from __future__ import annotations

import asyncio
import time

from companion import schema
from companion.mission import AgentConfigIn, FieldRadarIn
from companion.preflight import _Seen, _radar_check
from companion.sensing.sapient_server import SapientServer
from sim_bridge.field_radar import SapientSender
from tests.unit.test_sensing import _scan


def test_scans_cross_a_real_tcp_link_and_garbage_is_counted_not_fatal() -> None:
    async def main() -> tuple[list[schema.RadarScan], SapientServer]:
        got: list[schema.RadarScan] = []
        srv = SapientServer("127.0.0.1:0", "sitl-radar-2", 2, got.append)
        srv.port = 0
        await srv.start()
        assert srv._server is not None
        port = srv._server.sockets[0].getsockname()[1]
        loop = asyncio.get_running_loop()
        good = SapientSender("127.0.0.1", port, "sitl-radar-2")
        rogue = SapientSender("127.0.0.1", port, "someone-else")
        await loop.run_in_executor(None, good.send, _scan(10.0, [(12.0, 0.3, -0.1)]))
        await loop.run_in_executor(None, rogue.send, _scan(10.5, [(3.0, 0.0, 0.0)]))
        await loop.run_in_executor(None, good.send, _scan(11.0, []))
        for _ in range(100):
            if len(got) >= 2:
                break
            await asyncio.sleep(0.02)
        good.close(), rogue.close()
        await asyncio.sleep(0.05)
        srv.close()
        return got, srv

    got, srv = asyncio.run(main())
    assert [len(s.detections) for s in got] == [1, 0]
    assert srv.refused["unknown node_id"] == 2 and srv.connections == 2


def test_preflight_radar_line_for_a_field_radar() -> None:
    from companion.mission import MissionIn

    mission = MissionIn.model_validate({"mission": "m", "target": {"mu0": [0, 0, 30, 0, 0, 0], "goal_m": [1, 1, 30]}})
    cfg = AgentConfigIn(agent_id=2, mission_file="x", insecure=True, radar_source="sapient",
                        radar=FieldRadarIn(lever_arm_frd_m=[0.1, 0.0, 0.05], max_age_s=0.5))
    seen = _Seen()
    none = _radar_check(cfg, mission, seen, 5.0)
    assert not none.ok and "no scans" in none.detail and "lever arm [0.1, 0.0, 0.05]" in none.detail
    now = time.time()
    seen.scans += [(_scan(now - 0.02, []), now), (_scan(now - 0.01, [(9.0, 0.1, 0.0)]), now)]
    ok = _radar_check(cfg, mission, seen, 1.0)
    assert ok.ok and "2 scan(s) (1 empty)" in ok.detail
    seen.scans.append((_scan(now - 2.0, []), now))  # a radar whose clock is 2 s behind
    assert not _radar_check(cfg, mission, seen, 1.0).ok
