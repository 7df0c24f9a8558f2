"""The bridge process: vehicles on UDP, the world on Zenoh, one simulation clock (thin asyncio shell).

Lock-step (default): at step k the bridge publishes ``sim/radar/<id>``, ``sim/truth/**`` and
then ``sim/clock`` (step k, t_k = kΔt). It then waits until every live companion
(liveliness ``alive/<id>``) has published ``sim/step_done/<id>`` for step k, or until the
wall-time deadline passes, and integrates vehicles and target from t_k to t_{k+1} in
substeps (physics and telemetry on simulation time). With ``exchange_setpoints`` (the default)
it stops at every substep boundary t inside the step, publishes ``sim/tick`` after the telemetry
of t and waits for each of the step's companions to answer it (``step_done`` with that substep),
having sent its setpoint for t: the companions' setpoint stream within the step, on simulated
time. MAVLink input that arrives while it waits is stamped with the time it waits at. ``realtime``: simulation time is wall time since start; physics
runs at 50 Hz and steps fall on multiples of Δt.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import multiprocessing
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion import schema
from companion.frames import GeodeticOrigin, ned_to_enu
from companion.schema import keys
from companion.signing import load_signing_key, parse_signing_key
from companion.sensing.transform import Mounting, Pose
from sim_bridge.fault_injection import VehicleFaults
from sim_bridge.field_radar import SapientSender, simulate_scan
from sim_bridge.mavlink_endpoint import MavlinkEndpoint, Signing
from sim_bridge.pty_link import PtyLink
from sim_bridge.tlog import TlogWriter
from sim_bridge.udp import LinkAddress, UdpLinks
from sim_bridge.scenario import ScenarioIn
from sim_bridge.vehicle import Flavour, Geofence, Vehicle, VehicleConfig
from sim_bridge import target_behaviour
from sim_bridge.world import RadarReading, StepTruth, Target, jamming_and_interference, plan_control, radar_readings

log = logging.getLogger(__name__)
REALTIME_TICK_S = 0.02
SETPOINT_WAIT_S = 0.25  # lock-step: longest wait for setpoints in flight before a step is integrated


@dataclass
class BridgeStats:
    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    cpu_time_s: float = 0.0
    deadline_misses: int = 0
    substep_deadline_misses: int = 0
    setpoint_waits_timed_out: int = 0
    step_done_received: int = 0
    dropped_messages: int = 0
    dropped: Counter[str] = field(default_factory=Counter)  # rejected Zenoh input by reason
    rejected: Counter[str] = field(default_factory=Counter)
    target_p1_failures: int = 0


@dataclass
class SimVehicle:
    agent_id: int
    vehicle: Vehicle
    endpoint: MavlinkEndpoint
    links: UdpLinks | PtyLink | None = None
    transport: str = "udp"  # "pty": the API link on a pseudo-terminal


def fence_to_local(min_enu: tuple[float, float, float], max_enu: tuple[float, float, float], home_enu: np.ndarray,
                   action: str) -> Geofence:
    """A mission-ENU box as a box in a vehicle's local NED frame (origin at its home)."""
    lo = np.asarray(min_enu) - home_enu
    hi = np.asarray(max_enu) - home_enu
    return Geofence((lo[1], lo[0], -hi[2]), (hi[1], hi[0], -lo[2]), action)


def build_vehicles(sc: ScenarioIn, origin: GeodeticOrigin, signing_time_s: float) -> list[SimVehicle]:
    out = []
    signing = None
    mav = sc.bridge.mavlink
    if mav.signing_key_file:
        signing = Signing(load_signing_key(mav.signing_key_file))
    elif mav.signing_key_hex:
        signing = Signing(parse_signing_key(mav.signing_key_hex))
    vc, af = sc.bridge.vehicle, sc.airframe
    for agent in sorted(sc.agents, key=lambda a: a.id):
        start = np.asarray(agent.position_m, dtype=float)
        home = np.array([start[0], start[1], 0.0]) if agent.airborne else start
        fence = fence_to_local(sc.area.min, sc.area.max, home, sc.bridge.geofence_action)
        cfg = VehicleConfig(Flavour(agent.flavour), tau_s=vc.tau_s, a_max_m_s2=af.a_max_m_s2,
                            v_max_h_m_s=af.v_max_m_s, v_max_up_m_s=af.v_max_up_m_s,
                            v_max_down_m_s=af.v_max_down_m_s, offboard_loss_s=vc.offboard_loss_s,
                            guided_timeout_s=vc.guided_timeout_s, link_loss_s=vc.link_loss_s,
                            link_loss_action=vc.link_loss_action, battery_endurance_s=vc.battery_endurance_s,
                            geofence=fence)
        v = Vehicle(cfg)
        if agent.airborne:
            v.start_airborne(start[2])
        ep = MavlinkEndpoint(v, agent.sysid or agent.id, origin, home,
                             links=("api",) if agent.mavlink == "pty" else _link_names(sc), signing=signing,
                             signing_time_s=signing_time_s)
        out.append(SimVehicle(agent.id, v, ep, transport=agent.mavlink))
    return out


def _link_names(sc: ScenarioIn) -> tuple[str, ...]:
    return ("api", "gcs") if sc.bridge.mavlink.gcs_port else ("api",)


def link_addresses(sc: ScenarioIn, agent_id: int) -> list[LinkAddress]:
    """PX4 SITL convention: instance k = agent id − 1 sends its API link to api_port_base + k, GCS to gcs_port."""
    m = sc.bridge.mavlink
    k = agent_id - 1
    local_port = m.local_api_port_base + k if m.local_api_port_base else 0
    agent = next((a for a in sc.agents if a.id == agent_id), None)
    remote_host = agent.mavlink_host if agent is not None and agent.mavlink_host else m.host
    links = [LinkAddress("api", (remote_host, m.api_port_base + k), (m.host, local_port))]
    if m.gcs_port:
        links.append(LinkAddress("gcs", (m.host, m.gcs_port), (m.host, 0)))
    return links


class Bridge:
    def __init__(self, scenario: ScenarioIn, realtime: bool = False, wall: Callable[[], float] = time.monotonic,
                 unix_time: Callable[[], float] = time.time, use_zenoh: bool = True,
                 tlog_dir: Path | None = None) -> None:
        self.sc = scenario
        self.tlog_dir = tlog_dir
        self._tlogs: list[TlogWriter] = []
        self.realtime = realtime
        self._wall = wall
        self.origin = GeodeticOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
        self.vehicles = build_vehicles(scenario, self.origin, unix_time())
        seeds = np.random.SeedSequence(scenario.seed).spawn(1 + len(self.vehicles))
        self.target = Target(scenario.target_spec(), np.random.default_rng(seeds[0]))
        # the target's behaviour (sim_bridge.target_behaviour) as the in-process runner flies it; its own stream
        behaviour_ss = np.random.SeedSequence(scenario.seed).spawn(2 + len(self.vehicles))[-1]
        self._behaviour_rng = np.random.default_rng(behaviour_ss)
        self._radar_rngs = {sv.agent_id: np.random.default_rng(s) for sv, s in zip(self.vehicles, seeds[1:])}
        self.Sigma = np.diag(scenario.radar.Sigma_diag)
        #: the field path (`[sitl] radar_path = "sapient"`): each drone's radar emulated in its frame, sent as SAPIENT
        self._field: dict[int, SapientSender] = {}
        if scenario.sitl.radar_path == "sapient":
            for a in scenario.agents:
                self._field[a.id] = SapientSender(a.mavlink_host or "127.0.0.1", scenario.sitl.radar_port_base + a.id,
                                                  f"sitl-radar-{a.id}")
        self.step = 0
        self.sim_time = 0.0
        self.stats = BridgeStats()
        self.use_zenoh = use_zenoh
        self._session: Any = None
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._live: set[int] = set()
        self._recorder_alive = False
        self._done: dict[int, tuple[int, int]] = {}  # per agent: the latest (step, substep) it reported
        self._substep = 0  # lock-step: the substep of this step the bridge waits at (0: the step's start)
        self._setpoints_sent: dict[int, int] = {}  # per agent, from its step_done (lock-step hand-over)
        self._step_members: set[int] = set()  # companions alive when this step's clock went out
        self._progress = asyncio.Event()
        self._stop = asyncio.Event()
        self._t0_wall = 0.0
        self.truth_log: list[StepTruth] = []
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None

    # ------------------------------------------------------------------ setup
    async def open(self) -> None:
        for sv in self.vehicles:
            tap = None
            if self.tlog_dir is not None:
                tlog = TlogWriter(self.tlog_dir / f"vehicle{sv.agent_id}.tlog")
                self._tlogs.append(tlog)
                tap = tlog.write_datagram
            if sv.transport == "pty":
                d = self.sc.bridge.mavlink.pty_link_dir
                sv.links = PtyLink(sv.endpoint, self.now, Path(d) / f"agent{sv.agent_id}" if d else None, tap=tap)
            else:
                sv.links = UdpLinks(sv.endpoint, link_addresses(self.sc, sv.agent_id), self.now, tap=tap)
            await sv.links.open()
        if self.use_zenoh:
            self._open_zenoh()
        # The target's P1 runs in a worker process (spawned: no fork of zenoh's threads); warm it up now.
        self._pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        await asyncio.get_running_loop().run_in_executor(self._pool, plan_control, self.target.spec,
                                                         self.target.state.copy())

    def _plan(self) -> "asyncio.Future[tuple[np.ndarray, str]]":
        """The target's P1 at this step toward the goal its behaviour gives (`target_behaviour.goal_at`)."""
        goal = target_behaviour.goal_at(self.sc.target_behaviour, self._mission_step(), self.target.state,
                                        self.target.spec.goal)
        if self.target.spec.planner == "none":
            done: asyncio.Future[tuple[np.ndarray, str]] = asyncio.get_running_loop().create_future()
            done.set_result(plan_control(self.target.spec, self.target.state, goal))
            return done
        return asyncio.get_running_loop().run_in_executor(self._pool, plan_control, self.target.spec,
                                                          self.target.state.copy(), goal)

    def _target_control(self, planned: tuple[np.ndarray, str]) -> np.ndarray:
        """The force the target applies this step: its P1's, perturbed by its behaviour (evasive jinks)."""
        u = self.target.take_control(planned)
        if self.target.landed:
            return u
        return target_behaviour.perturb_control(self.sc.target_behaviour, self._mission_step(), u,
                                                self.target.spec.u_max, self._behaviour_rng)

    def _mission_step(self) -> int:
        """Steps since the mission start (`start_s`, after the SITL warm-up): the behaviour's step counter,
        as the in-process runner's step t."""
        return max(0, self.step - int(round(self.sc.start_s / self.sc.dt_s)))

    def _open_zenoh(self) -> None:
        from companion.zenoh_io import open_session, to_loop

        loop = asyncio.get_running_loop()
        m = self.sc.mission
        zen = self.sc.bridge.zenoh
        self._session = open_session(zen.listen, zen.connect, tls_dir=zen.tls_dir,
                                     tls_name="bridge", mission=m)
        s = self._session
        self._pubs["clock"] = s.declare_publisher(keys.sim_clock(m))
        self._pubs["tick"] = s.declare_publisher(keys.sim_tick(m))
        self._pubs["truth"] = s.declare_publisher(keys.sim_truth_state(m))
        self._pubs["events"] = s.declare_publisher(keys.sim_truth_events(m))
        for sv in self.vehicles:
            self._pubs[f"radar/{sv.agent_id}"] = s.declare_publisher(keys.sim_radar(m, sv.agent_id))
        self._subs.append(s.declare_subscriber(keys.step_done_all(m), to_loop(loop, self._on_step_done)))
        self._subs.append(s.declare_subscriber(keys.sim_fault_all(m), to_loop(loop, self._on_fault)))
        self._subs.append(s.liveliness().declare_subscriber(keys.alive_all(m), to_loop(loop, self._on_alive),
                                                            history=True))
        self._subs.append(s.liveliness().declare_subscriber(keys.recorder_alive(m), to_loop(loop, self._on_recorder),
                                                            history=True))

    def close(self) -> None:
        for tx in self._field.values():
            tx.close()
        for sv in self.vehicles:
            if sv.links is not None:
                sv.links.close()
        for tlog in self._tlogs:
            tlog.close()
        self._tlogs.clear()
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def now(self) -> float:
        """Simulation time: the lock-step time, or wall time since start in real-time mode."""
        return self._wall() - self._t0_wall if self.realtime else self.sim_time

    def stop(self) -> None:
        self._stop.set()

    # ------------------------------------------------------------------ zenoh input (on the loop)
    def _drop(self, reason: str, key: str) -> None:
        self.stats.dropped_messages += 1
        self.stats.dropped[reason.split(":")[0][:60]] += 1
        log.warning("dropped message on %s: %s", key[:200], reason[:300])

    def _on_step_done(self, key: str, data: bytes, is_put: bool) -> None:
        try:
            msg = schema.decode_from(key, data, schema.StepDone)
        except schema.SchemaError as exc:
            self._drop(exc.reason, key)
            return
        if msg.step > self.step:  # a step not yet run cannot be done: spoofed or corrupt
            self._drop(f"future step: step_done {msg.step} during step {self.step}", key)
            return
        if msg.step == self.step and msg.substep > self._substep:
            self._drop(f"future substep: step_done {msg.step}.{msg.substep} during {self.step}.{self._substep}", key)
            return
        agent = int(msg.sender)
        self._done[agent] = max(self._done.get(agent, (-1, 0)), (msg.step, msg.substep))
        if msg.setpoints_sent is not None:
            self._setpoints_sent[agent] = max(self._setpoints_sent.get(agent, 0), msg.setpoints_sent)
        self.stats.step_done_received += 1
        self._progress.set()

    def _on_recorder(self, key: str, data: bytes, is_put: bool) -> None:
        self._recorder_alive = is_put
        self._progress.set()

    def _on_fault(self, key: str, data: bytes, is_put: bool) -> None:
        try:
            msg = schema.decode_from(key, data, schema.SimFault)
        except schema.SchemaError as exc:
            self._drop(exc.reason, key)
            return
        for sv in self.vehicles:
            if sv.agent_id == msg.agent_id:
                sv.endpoint.faults = VehicleFaults.from_message(msg)
                log.warning("fault injection on vehicle %d: %s", msg.agent_id, sv.endpoint.faults)

    def _on_alive(self, key: str, data: bytes, is_put: bool) -> None:
        try:
            _m, topic, ident = schema.parse_key(key)
        except schema.SchemaError:
            self.stats.dropped_messages += 1
            return
        if topic != "alive" or not isinstance(ident, int):
            return
        if is_put:
            self._live.add(ident)
        else:
            self._live.discard(ident)
            log.warning("companion %d left", ident)
        self._progress.set()

    def all_done(self, step: int, substep: int = 0) -> bool:
        """Every companion that was live when step's clock went out and still is has reported it (its substep).

        One that joins mid-step did not get this step's clock: it is waited for from the next step on."""
        return all(self._done.get(i, (-1, 0)) >= (step, substep) for i in self._live & self._step_members)

    # ------------------------------------------------------------------ step outputs
    def _agent_positions(self) -> tuple[dict[int, np.ndarray], dict[int, bool]]:
        pos = {sv.agent_id: sv.endpoint.mission_enu() for sv in self.vehicles}
        air = {sv.agent_id: sv.vehicle.flying for sv in self.vehicles}
        return pos, air

    def observe(self) -> StepTruth:
        pos, air = self._agent_positions()
        tgt = self.target.state[:3]
        jam, pairs = jamming_and_interference(tgt, pos, air, self.sc.radar.range_m)
        readings = radar_readings(tgt, pos, self.sc.radar.range_m, self.Sigma, self._radar_rngs)
        truth = StepTruth(self.step, self.target.state.copy(), self.target.landed, jam, pairs,
                          self.target.jammed_s, readings)
        return truth

    def publish(self, truth: StepTruth, final: bool = False) -> None:
        if self._session is None:
            return
        t = self.now()
        common = dict(sender="bridge", time_pertaining=self.sim_time, time_sent=max(t, 0.0))
        self._publish_radar(truth.step, self.sim_time, truth.radar)
        agents = tuple(schema.AgentTruth(agent_id=sv.agent_id,
                                         state_enu=tuple(map(float, np.concatenate(
                                             [sv.endpoint.mission_enu(), ned_to_enu(sv.vehicle.velocity_ned)]))),
                                         armed=sv.vehicle.armed, mode=sv.vehicle.mode.value,
                                         battery_fraction=sv.vehicle.battery_fraction) for sv in self.vehicles)
        self._pubs["truth"].put(schema.encode(schema.SimTruth(
            step=truth.step, target_state_enu=tuple(map(float, truth.target_state)), target_landed=truth.target_landed,
            agents=agents, **common)))
        self._pubs["events"].put(schema.encode(schema.SimTruthEvents(
            step=truth.step, jamming=truth.jamming, interference=truth.interference,
            jammed_seconds=truth.jammed_seconds, **common)))
        self._pubs["clock"].put(schema.encode(schema.SimClock(
            step=truth.step, sim_time_s=self.sim_time, dt_s=self.sc.dt_s,
            mode="realtime" if self.realtime else "lockstep", final=final,
            setpoint_period_s=self._exchange_period(), **common)))

    def _exchange_period(self) -> float | None:
        """Lock-step with `exchange_setpoints`: the substep period at which setpoints are asked for (else None)."""
        ls = self.sc.bridge.lockstep
        if self.realtime or not ls.exchange_setpoints:
            return None
        return self.sc.dt_s / max(1, math.ceil(self.sc.dt_s / ls.substep_s - 1e-9))

    def _publish_radar(self, step: int, t: float, readings: tuple[RadarReading, ...]) -> None:
        if self._session is None:
            return
        if self._field:
            self._field_scans(t)
            return
        for r in readings:
            meas = None if r.measurement is None else tuple(float(x) for x in r.measurement)
            msg = schema.SimRadar(sender="bridge", time_pertaining=t, time_sent=max(self.now(), 0.0), agent_id=r.agent_id,
                                  step=step, detected=meas is not None, measurement=meas)
            self._pubs[f"radar/{r.agent_id}"].put(schema.encode(msg))

    def _field_scans(self, t: float) -> None:
        """The field path: every drone's radar scan at time t, in its own frame, with the vehicle's attitude."""
        f = self.sc.sitl.field_radar
        mount = Mounting(tuple(f.lever_arm_frd_m), *f.mounting_rpy_rad)  # type: ignore[arg-type]
        vol = schema.ScanVolume(max_range_m=self.sc.radar.range_m, azimuth_min_rad=f.azimuth_limits_rad[0],
                                azimuth_max_rad=f.azimuth_limits_rad[1], elevation_min_rad=f.elevation_limits_rad[0],
                                elevation_max_rad=f.elevation_limits_rad[1])
        tgt = self.target.state[:3]
        for sv in self.vehicles:
            v = sv.vehicle
            pose = Pose(t, sv.endpoint.mission_enu(), v.roll_rad, v.pitch_rad, v.yaw_rad)
            scan = simulate_scan(t, sv.agent_id, tgt, pose, mount, vol, self.sc.radar.range_m, np.asarray(f.sigma),
                                 self._radar_rngs[sv.agent_id], sensor=f"sitl-radar-{sv.agent_id}")
            self._field[sv.agent_id].send(scan)

    def _radar_between_steps(self, t: float, target_pos: np.ndarray) -> None:
        """With radar.rate_hz above the step rate: extra readings at multiples of 1/rate inside the step.

        The target moves once per step (discrete model), so its position is interpolated between x_k and x_{k+1}.
        """
        rate = self.sc.bridge.radar_rate_hz
        if rate is None or self._session is None:
            return
        k = t * rate
        if abs(k - round(k)) > 1e-6 or abs(t / self.sc.dt_s - round(t / self.sc.dt_s)) < 1e-9:
            return
        pos, _air = self._agent_positions()
        self._publish_radar(self.step, t, radar_readings(target_pos, pos, self.sc.radar.range_m, self.Sigma,
                                                         self._radar_rngs))

    def physics(self, t: float) -> None:
        for sv in self.vehicles:
            sv.vehicle.advance(t)
            sv.endpoint.tick(t)
            if sv.links is not None:
                sv.links.flush()

    # ------------------------------------------------------------------ run
    async def run(self, duration_s: float | None = None) -> BridgeStats:
        duration = duration_s if duration_s is not None else self.sc.duration_s
        cpu0, wall0 = time.process_time(), self._wall()
        self._t0_wall = wall0
        if not self.realtime:
            await self._wait_for_start()
        self.physics(self.now())
        try:
            if self.realtime:
                await self._run_realtime(duration)
            else:
                await self._run_lockstep(duration)
        except concurrent.futures.process.BrokenProcessPool:
            if not self._stop.is_set():
                raise
            log.info("target planner worker stopped with the bridge")  # a signal to the whole process group
        finally:
            self.stats.wall_time_s = self._wall() - wall0
            self.stats.cpu_time_s = time.process_time() - cpu0
            self.stats.sim_time_s = self.sim_time
            self.stats.steps = self.step
            self.stats.target_p1_failures = self.target.p1_failures
            for sv in self.vehicles:
                self.stats.rejected.update(sv.endpoint.rejected)
        return self.stats

    async def _wait_for_start(self) -> None:
        want = self.sc.bridge.lockstep.wait_for_companions
        recorder = self.sc.bridge.lockstep.wait_for_recorder and self.use_zenoh
        deadline = self._wall() + self.sc.bridge.lockstep.start_timeout_s
        while (len(self._live) < want or (recorder and not self._recorder_alive)) and not self._stop.is_set():
            self._progress.clear()
            try:
                await asyncio.wait_for(self._progress.wait(), max(0.0, deadline - self._wall()))
            except TimeoutError:
                log.warning("starting with %d of %d companions%s", len(self._live), want,
                            ", no recorder" if recorder and not self._recorder_alive else "")
                return

    def _finished(self, duration: float | None) -> bool:
        return self._stop.is_set() or (duration is not None and self.sim_time >= duration - 1e-9)

    async def _run_lockstep(self, duration: float | None) -> None:
        dt, sub = self.sc.dt_s, self.sc.bridge.lockstep.substep_s
        n_sub = max(1, math.ceil(dt / sub - 1e-9))
        while True:
            truth = self.observe()
            self.truth_log.append(truth)
            final = self._finished(duration)
            self._step_members = set(self._live)
            self.publish(truth, final)
            if final:
                return
            control_task = self._plan()
            w_step = self._wall()
            await self._wait_step_done(self.step)
            if self.sc.bridge.lockstep.max_speedup > 0:
                await asyncio.sleep(max(0.0, w_step + dt / self.sc.bridge.lockstep.max_speedup - self._wall()))
            await _drain_pending_io()
            await self._wait_setpoints()
            t0 = self.sim_time
            p0 = self.target.state[:3].copy()
            control = self._target_control(await control_task)
            if t0 + dt > self.sc.start_s + 1e-9:  # held until released (SITL warm-up)
                self.target.advance(control, bool(truth.jamming))
            p1 = self.target.state[:3].copy()
            exchange = self._exchange_period() is not None and self._session is not None
            for i in range(1, n_sub + 1):
                self.sim_time = t0 + dt * i / n_sub
                self.physics(self.sim_time)
                self._radar_between_steps(self.sim_time, p0 + (p1 - p0) * i / n_sub)
                if exchange and i < n_sub:
                    await self._exchange(i)
            self._substep = 0
            self.step += 1
            self.sim_time = self.step * dt

    async def _exchange(self, substep: int) -> None:
        """Inside the step at substep `substep`: ask the step's companions for their setpoints for now (the
        telemetry of now went out in `physics`), wait for their answers and for the setpoints themselves."""
        self._substep = substep
        now = max(self.now(), 0.0)
        self._pubs["tick"].put(schema.encode(schema.SimTick(sender="bridge", time_pertaining=self.sim_time,
                                                            time_sent=now, step=self.step, substep=substep,
                                                            sim_time_s=self.sim_time)))
        await self._wait_step_done(self.step, substep)
        await _drain_pending_io()
        await self._wait_setpoints()

    async def _wait_step_done(self, step: int, substep: int = 0) -> None:
        ls = self.sc.bridge.lockstep
        deadline = self._wall() + (ls.substep_deadline_s if substep else ls.deadline_s)
        while not self.all_done(step, substep) and not self._stop.is_set():
            self._progress.clear()
            remaining = deadline - self._wall()
            if remaining <= 0:
                missing = sorted(i for i in self._live & self._step_members
                                 if self._done.get(i, (-1, 0)) < (step, substep))
                if substep:
                    self.stats.substep_deadline_misses += 1
                    log.warning("step %d.%d: substep deadline passed, missing %s", step, substep, missing)
                else:
                    self.stats.deadline_misses += 1
                    log.warning("step %d: deadline passed, missing %s", step, missing)
                return
            try:
                await asyncio.wait_for(self._progress.wait(), remaining)
            except TimeoutError:
                continue

    async def _wait_setpoints(self) -> None:
        """Let each vehicle read the setpoints its companion said it sent before step_done.

        UDP datagrams are in the socket when the Zenoh message arrives, but a pty hands the bytes on from a
        kernel worker, which a loaded machine runs late: integrating then would fly the step on the previous
        setpoint and trip the emulated offboard-loss failsafe. Bounded by `SETPOINT_WAIT_S` of wall time
        (a lossy link loses setpoints for good); counted in `stats.setpoint_waits_timed_out`.
        """
        deadline = self._wall() + SETPOINT_WAIT_S
        while True:
            behind = [sv.agent_id for sv in self.vehicles
                      if sv.endpoint.setpoints_seen < self._setpoints_sent.get(sv.agent_id, 0)]
            if not behind:
                return
            if self._wall() >= deadline or self._stop.is_set():
                self.stats.setpoint_waits_timed_out += 1
                log.debug("step %d: setpoints still in flight for agents %s", self.step, behind)
                return
            await asyncio.sleep(0.002)
            await _drain_pending_io()

    async def _run_realtime(self, duration: float | None) -> None:
        dt = self.sc.dt_s
        control_task: asyncio.Future[Any] | None = None
        truth: StepTruth | None = None
        next_tick = 0.0
        next_step_t = 0.0
        rate = self.sc.bridge.radar_rate_hz
        next_radar_t = math.inf if rate is None else 1.0 / rate
        while True:
            now = self.now()
            self.physics(now)
            if now + 1e-9 >= next_step_t:
                if control_task is not None and truth is not None:
                    control = self._target_control(await control_task)
                    if now > self.sc.start_s + 1e-9:
                        self.target.advance(control, bool(truth.jamming))
                    self.step += 1
                self.sim_time = self.step * dt
                truth = self.observe()
                self.truth_log.append(truth)
                final = self._finished(duration)
                self.publish(truth, final)
                if final:
                    return
                control_task = self._plan()
                next_step_t = (self.step + 1) * dt
                if rate is not None:
                    next_radar_t = self.sim_time + 1.0 / rate
            elif now + 1e-9 >= next_radar_t and rate is not None:
                # between steps: the target's position is extrapolated from its state at the step
                frac = now - self.sim_time
                tgt = self.target.state[:3] + self.target.state[3:6] * frac
                pos, _air = self._agent_positions()
                self._publish_radar(self.step, now, radar_readings(tgt, pos, self.sc.radar.range_m, self.Sigma,
                                                                   self._radar_rngs))
                next_radar_t += 1.0 / rate
            next_tick += REALTIME_TICK_S
            delay = next_tick - self.now()
            if delay < -0.5:  # fell far behind: do not try to catch up in a burst
                next_tick = self.now()
            try:
                await asyncio.wait_for(self._stop.wait(), max(0.0, delay))
            except TimeoutError:
                pass
            if self._stop.is_set():
                return


async def _drain_pending_io() -> None:
    """Let datagrams already queued on the sockets be handled before the step is integrated.

    One loop iteration polls the selector and schedules the protocol callbacks; a second
    runs them. This yields to the loop; it does not wait for time to pass.
    """
    for _ in range(2):
        await asyncio.sleep(0)

