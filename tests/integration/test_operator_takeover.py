"""An operator's emergency LAND sent to the vehicle directly (bypassing the companion, as the console's
emergency path does) is respected: the companion says "operator took over", stops streaming and
commands nothing more (no re-engage, no arm) until an explicit `engage` (issue 17; companion.engage).

The LAND is a COMMAND_LONG injected into the vehicle's link by the relay on it, from a GCS system id;
the relay's tap sees what the companion sends.
"""
from __future__ import annotations

import math
import time

import pytest
from pymavlink.dialects.v20 import common as M

from companion import schema
from companion.zenoh_io import query
from tests.integration.team import running_team, scenario_text

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
ZENOH_BASE, MAV_BASE = 20260, 27360


def _land_from_gcs() -> bytes:
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    return M.MAVLink_command_long_message(1, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan, math.nan, math.nan,
                                          0).pack(mav)


def test_operator_land_is_a_take_over_until_engage(tmp_path):
    text = scenario_text("takeover", 1, ZENOH_BASE, MAV_BASE, steps=10_000, max_speedup=20.0)
    with running_team(tmp_path, text, relay=True) as team:
        team.wait(lambda: 1 in team.status and team.status[1].mode == "tracking" and team.step() >= 3, 120, "tracking")
        relay = team.relays[1]
        t_land = time.monotonic()
        relay.inject_to_bridge(_land_from_gcs())
        team.wait(lambda: team.event_since(t_land, "operator took over") is not None, 30, "the take-over event")
        t_event = time.monotonic()
        time.sleep(2.0)
        with relay.tap.lock:
            after = [t for t, _ in relay.tap.setpoints if t >= t_event + 0.3]
            commands = [c for t, c, _ in relay.tap.commands if t >= t_event]
        assert not after, f"{len(after)} setpoints streamed after the take-over"
        assert not commands, f"the companion commanded {commands} after the take-over"
        assert team.event_since(t_land, "re-engaging") is None
        team.wait(lambda: team.status[1].mode == "taken_over", 10, "status taken_over")
        cmd = schema.Command(sender="gcs", time_pertaining=0.0, time_sent=0.0, request_id="eng-1", command="engage")
        replies = [schema.decode(r, schema.CommandReply) for r in
                   query(team.session, schema.keys.cmd(team.mission, 1), schema.encode(cmd))]
        assert replies and replies[0].accepted, replies
        t_engage = time.monotonic()
        team.wait(lambda: team.event_since(t_engage, "engage ") is not None, 30, "the engage sequence to start again")
        assert team.alive()
