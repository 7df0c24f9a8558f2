import pytest

from companion.engage import Ack, Command, EngageMachine, Phase, Telemetry


def tel(t, healthy=True, armed=False, mode="hold", alt=0.0, landed=True):
    return Telemetry(t, healthy, armed, mode, alt, landed)


def test_px4_sequence():
    m = EngageMachine("px4", takeoff_altitude_m=30.0)
    assert m.on_telemetry(tel(0, healthy=False)) == []
    assert m.on_telemetry(tel(1)) == [Command("arm")]
    m.on_ack(Ack(1.1, "arm", True))
    assert m.on_telemetry(tel(1.2, armed=True)) == [Command("takeoff", 30.0)]
    m.on_ack(Ack(1.3, "takeoff", True))
    assert m.on_telemetry(tel(5, armed=True, mode="takeoff", alt=15)) == []
    assert m.phase is Phase.TAKING_OFF
    m.on_telemetry(tel(9, armed=True, mode="hold", alt=29.5))
    assert m.phase is Phase.PRE_STREAM and m.wants_stream
    assert m.on_telemetry(tel(9.5, armed=True, mode="hold", alt=30)) == []
    assert m.on_telemetry(tel(10.1, armed=True, mode="hold", alt=30)) == [Command("set_mode", "offboard")]
    m.on_ack(Ack(10.2, "set_mode", True))
    m.on_telemetry(tel(10.3, armed=True, mode="offboard", alt=30))
    assert m.phase is Phase.TRACKING


def test_ardupilot_sets_guided_before_arming_and_never_prestreams():
    m = EngageMachine("ardupilot", takeoff_altitude_m=20.0)
    assert m.on_telemetry(tel(0)) == [Command("set_mode", "guided")]
    assert not m.wants_stream
    m.on_ack(Ack(0.1, "set_mode", True))
    assert m.on_telemetry(tel(0.2, mode="guided")) == [Command("arm")]
    m.on_ack(Ack(0.3, "arm", True))
    assert m.on_telemetry(tel(0.4, armed=True, mode="guided")) == [Command("takeoff", 20.0)]
    m.on_telemetry(tel(6, armed=True, mode="guided", alt=19.5))
    assert m.phase is Phase.TRACKING and m.wants_stream


def test_refusal_is_retried_then_fails_with_reason():
    m = EngageMachine("px4", takeoff_altitude_m=30.0, max_retries=2)
    assert m.on_telemetry(tel(0)) == [Command("arm")]
    assert m.on_ack(Ack(0.1, "arm", False, "pre-arm check failed")) == [Command("arm")]
    assert m.on_ack(Ack(0.2, "arm", False, "pre-arm check failed")) == [Command("arm")]
    assert m.on_ack(Ack(0.3, "arm", False, "pre-arm check failed")) == []
    assert m.phase is Phase.FAILED
    assert "pre-arm check failed" in m.events[-1].message


def test_timeout_is_retried():
    m = EngageMachine("px4", takeoff_altitude_m=30.0, command_timeout_s=1.0)
    assert m.on_telemetry(tel(0)) == [Command("arm")]
    assert m.on_telemetry(tel(0.5)) == []
    assert m.on_telemetry(tel(1.6)) == [Command("arm")]
    assert any("timed out" in e.message for e in m.events)


def test_ack_for_other_command_is_ignored():
    m = EngageMachine("px4", takeoff_altitude_m=30.0)
    m.on_telemetry(tel(0))
    assert m.on_ack(Ack(0.1, "takeoff", False, "x")) == []
    assert m.phase is Phase.ARMING


def test_leaving_offboard_reengages():
    m = EngageMachine("px4", takeoff_altitude_m=30.0, pre_stream_s=0.0)
    m.phase = Phase.TRACKING
    m.on_telemetry(tel(0, armed=True, mode="hold", alt=30))
    assert m.phase is Phase.PRE_STREAM


def test_health_timeout_and_bad_flavour():
    m = EngageMachine("px4", takeoff_altitude_m=30.0, health_timeout_s=5.0)
    m.on_telemetry(tel(0, healthy=False))
    m.on_telemetry(tel(6, healthy=False))
    assert m.phase is Phase.FAILED
    with pytest.raises(ValueError):
        EngageMachine("betaflight", takeoff_altitude_m=30.0)


def tracking_px4():
    m = EngageMachine("px4", takeoff_altitude_m=30.0, pre_stream_s=0.0)
    m.on_telemetry(tel(0, armed=True, mode="hold", alt=30, landed=False))
    m.on_telemetry(tel(0.1, armed=True, mode="hold", alt=30, landed=False))
    m.on_telemetry(tel(0.2, armed=True, mode="offboard", alt=30, landed=False))
    assert m.phase is Phase.TRACKING
    return m


@pytest.mark.parametrize("mode", ["land", "rtl", "posctl"])
def test_operator_mode_change_is_a_take_over_not_a_re_engage(mode):
    m = tracking_px4()
    m.events.clear()
    assert m.on_telemetry(tel(1.0, armed=True, mode=mode, alt=29, landed=False)) == []
    assert m.taken_over and not m.wants_stream
    assert "operator took over" in m.events[-1].message and mode in m.events[-1].message
    for k in range(50):  # landing, then disarmed on the ground: never arms, never switches mode again
        t = 1.1 + k
        assert m.on_telemetry(tel(t, armed=k < 30, mode=mode, alt=max(0.0, 29 - k), landed=k >= 30)) == []
    assert m.phase is Phase.TAKEN_OVER


def test_autopilot_fallback_to_hold_still_re_engages():
    m = tracking_px4()
    m.on_telemetry(tel(1.0, armed=True, mode="hold", alt=30, landed=False))  # offboard timeout: the autopilot's own
    assert not m.taken_over and m.phase is Phase.PRE_STREAM


def test_a_sequence_started_in_land_after_engage_is_no_take_over():
    m = EngageMachine("px4", takeoff_altitude_m=30.0, pre_stream_s=0.0)  # the operator engaged again mid-landing
    m.on_telemetry(tel(0, armed=True, mode="land", alt=30, landed=False))
    assert m.on_telemetry(tel(0.1, armed=True, mode="land", alt=30, landed=False)) == [Command("set_mode", "offboard")]
    m.on_telemetry(tel(0.5, armed=True, mode="offboard", alt=30, landed=False))
    assert m.phase is Phase.TRACKING
    m.on_telemetry(tel(1.0, armed=True, mode="land", alt=30, landed=False))
    assert m.taken_over


def test_ardupilot_take_over_during_take_off():
    m = EngageMachine("ardupilot", takeoff_altitude_m=20.0)
    m.on_telemetry(tel(0))
    m.on_telemetry(tel(0.2, mode="guided"))
    m.on_telemetry(tel(0.4, armed=True, mode="guided"))
    assert m.phase is Phase.TAKING_OFF
    m.on_telemetry(tel(2.0, armed=True, mode="rtl", alt=5, landed=False))
    assert m.taken_over
