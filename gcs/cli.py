"""`trackjam gcs [serve|status|cmd|emergency] --config config/gcs.toml`.

- ``trackjam gcs --config F`` (or ``gcs serve``): the web console.
- ``trackjam gcs status --config F [--listen 3]``: one snapshot of the team as a terminal table,
  from the running console when one answers (the same model as the page), else from listening
  itself; exit 1 when nothing was heard from any companion or vehicle.
- ``trackjam gcs cmd land --agent all|ID --config F``: one team command; exit 1 when an agent
  refuses or does not answer.
- ``trackjam gcs emergency land|return --agent all|ID --config F``: straight to the autopilots over
  MAVLink, through the running console (which owns the GCS link) or on its own when none runs;
  only to vehicles verified as the mission's; exit 1 unless every vehicle acknowledged.
"""
from __future__ import annotations

import argparse
import asyncio
from typing import Any

COMMANDS = ("engage", "disengage", "hold", "return", "land", "set_goal", "set_weights")


def _config_arg(p: argparse.ArgumentParser, top: bool) -> None:
    p.add_argument("--config", default=None if top else argparse.SUPPRESS, help="console config TOML (config/gcs.toml)")


def _replay_arg(p: argparse.ArgumentParser, top: bool) -> None:
    p.add_argument("--replay", action="store_true", default=False if top else argparse.SUPPRESS,
                   help="the feed is a recording (`trackjam replay`): badge the page REPLAY and send no commands")


def add_arguments(p: argparse.ArgumentParser) -> None:
    _config_arg(p, True)
    _replay_arg(p, True)
    sub = p.add_subparsers(dest="gcs_action", metavar="ACTION")
    serve = sub.add_parser("serve", help="the web console (the default)")
    _config_arg(serve, False)
    _replay_arg(serve, False)
    s = sub.add_parser("status", help="one snapshot of the team as a terminal table")
    _config_arg(s, False)
    s.add_argument("--listen", type=float, default=3.0, help="seconds to listen before printing (default 3)")
    s.add_argument("--json", action="store_true", help="print the snapshot as JSON instead of a table")
    c = sub.add_parser("cmd", help="send one team command (exit 1 on a refusal or a missing answer)")
    _config_arg(c, False)
    c.add_argument("command", choices=COMMANDS)
    c.add_argument("--agent", default="all", help="all (default) or an agent id")
    c.add_argument("--goal", type=float, nargs=3, metavar=("E", "N", "U"), help="set_goal: goal in mission ENU (m)")
    c.add_argument("--weights", type=float, nargs=3, metavar=("W1", "W2", "W3"), help="set_weights: w1 w2 w3")
    c.add_argument("--listen", type=float, default=2.0, help="seconds to learn the live team first (default 2)")
    e = sub.add_parser("emergency", help="land/return vehicles directly over MAVLink, without the companions")
    _config_arg(e, False)
    e.add_argument("action", choices=("land", "return"))
    e.add_argument("--agent", default="all", help="all (default) or an agent id")
    e.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for each vehicle's ack")


def run(args: argparse.Namespace) -> int:
    from companion.cli.errors import UsageError
    from companion.mission import ConfigError
    from gcs import config as gcs_config

    if not args.config:
        raise UsageError("--config is required (e.g. config/gcs.toml)")
    try:
        cfg = gcs_config.load(args.config)
    except ConfigError as exc:
        raise UsageError(str(exc)) from exc
    action = getattr(args, "gcs_action", None) or "serve"
    if getattr(args, "replay", False):
        cfg.cfg = cfg.cfg.model_copy(update={"replay": True})
    from gcs.feed import FeedError

    try:
        if action == "serve":
            return asyncio.run(_serve(cfg))
        if action == "status":
            return asyncio.run(_status(cfg, args.listen, args.json))
        if action == "cmd":
            return asyncio.run(_cmd(cfg, args))
        return asyncio.run(_emergency(cfg, args))
    except FeedError as exc:
        raise UsageError(str(exc)) from exc
    except OSError as exc:  # a port already in use, an address that is not ours
        raise UsageError(f"cannot open a socket: {exc.strerror or exc}") from exc


def _agent(text: str) -> Any:
    from companion.cli.errors import UsageError

    if text == "all":
        return "all"
    try:
        aid = int(text)
    except ValueError:
        raise UsageError(f"--agent must be 'all' or an agent id, not {text!r}") from None
    if not 1 <= aid <= 255:
        raise UsageError(f"--agent {aid} is not in 1..255")
    return aid


async def _serve(cfg: Any) -> int:
    import signal

    from gcs.server import Console

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await Console(cfg).serve(stop)
    return 0


async def _listen_start(cfg: Any) -> tuple[Any, Any]:
    from gcs.feed import ZenohFeed, new_model

    model = new_model(cfg)
    feed = ZenohFeed(cfg, model)
    feed.open(asyncio.get_running_loop())
    return model, feed


async def _listen(cfg: Any, seconds: float) -> tuple[Any, Any]:
    model, feed = await _listen_start(cfg)
    await asyncio.sleep(seconds)  # the listening window: collect what the team publishes meanwhile
    return model, feed


def heard_anything(snap: dict[str, Any]) -> bool:
    """Some companion status or some vehicle heartbeat reached the console."""
    return any(a["status_age_s"] is not None or (a.get("vehicle") or {}).get("heartbeat_age_s") is not None
               for a in snap["agents"])


async def _own_snapshot(cfg: Any, seconds: float) -> dict[str, Any]:
    """No console runs: listen on Zenoh and, if the GCS port is free, on MAVLink, then judge with the same model."""
    import time

    from gcs.emergency import EmergencyLinks

    model, feed = await _listen_start(cfg)
    links = EmergencyLinks(list(cfg.cfg.emergency), cfg.signing_key)
    note = None
    try:
        try:
            await links.open()
        except OSError as exc:
            note = f"MAVLink not read: {exc.strerror or exc} (another program owns the GCS port)"
            links.close()
            links = None
        await asyncio.sleep(seconds)  # the listening window: collect what the team publishes meanwhile
        snap = model.snapshot(time.monotonic(), 0, links.by_agent() if links is not None else None)
    finally:
        feed.close()
        if links is not None:
            links.close()
    snap["links"] = cfg.links()
    snap["source"] = "listened " + f"{seconds:.0f} s" + (f"; {note}" if note else "")
    return snap


async def _status(cfg: Any, seconds: float, as_json: bool) -> int:
    import json

    from companion.cli.errors import UsageError
    from gcs import client
    from gcs.table import render

    try:
        snap = await asyncio.get_running_loop().run_in_executor(None, client.call, cfg, "/api/snapshot")
    except client.ConsoleRefused as exc:
        raise UsageError(str(exc)) from None
    if snap is not None and snap.get("mission") != cfg.cfg.mission:
        raise UsageError(f"the console at {client.base_url(cfg)} shows mission {snap.get('mission')!r}, "
                         f"not {cfg.cfg.mission!r}")
    if snap is not None:
        snap["source"] = f"console at {client.base_url(cfg)}"
    else:
        snap = await _own_snapshot(cfg, seconds)
    print(json.dumps(snap, indent=1) if as_json else render(snap))
    return 0 if heard_anything(snap) else 1


async def _cmd(cfg: Any, args: argparse.Namespace) -> int:
    import time

    from companion.cli.errors import UsageError
    from gcs import commands

    target = _agent(args.agent)
    try:
        cmd = commands.build(args.command, commands.RequestIds()(), time.time(), args.goal, args.weights)
    except commands.CommandError as exc:
        raise UsageError(str(exc)) from exc
    model, feed = await _listen(cfg, args.listen if target == "all" else min(args.listen, 0.5))
    try:
        expected = model.live_ids()
        c = cfg.cfg
        rnd = await asyncio.get_running_loop().run_in_executor(
            None, commands.send, commands.zenoh_query(feed.session), c.mission, target, cmd, expected,
            c.command_attempts, c.command_timeout_s)
    finally:
        feed.close()
    print(rnd.text())
    return 0 if rnd.ok else 1


async def _emergency(cfg: Any, args: argparse.Namespace) -> int:
    from companion.cli.errors import UsageError
    from gcs import client

    target = _agent(args.agent)
    if not cfg.cfg.emergency:
        raise UsageError("no [[emergency]] vehicle links in the config")
    if target != "all" and target not in {v.agent_id for v in cfg.cfg.emergency}:
        raise UsageError(f"agent {target} has no emergency link configured")
    body = {"action": args.action, "target": target, "timeout_s": args.timeout, "mission": cfg.cfg.mission}
    try:
        answer = await asyncio.get_running_loop().run_in_executor(
            None, lambda: client.call(cfg, "/api/emergency", body, timeout_s=args.timeout * 2 + 10))
    except client.ConsoleRefused as exc:
        raise UsageError(str(exc)) from None
    if answer is not None:
        print(f"through the console at {client.base_url(cfg)} (it owns the GCS MAVLink link)")
        results = answer["results"]
    else:
        results = [r.to_json() for r in await _emergency_alone(cfg, args, target)]
    for r in results:
        print(r["text"])
    return 0 if results and all(r["accepted"] for r in results) else 1


async def _emergency_alone(cfg: Any, args: argparse.Namespace, target: Any) -> list[Any]:
    """No console runs: own the GCS link for this one command, verify with the mission's geometry, command."""
    import time

    from companion.cli.errors import UsageError
    from gcs.emergency import EmergencyError, EmergencyLinks
    from gcs.feed import new_model

    model = new_model(cfg)
    links = EmergencyLinks(list(cfg.cfg.emergency), cfg.signing_key)
    try:
        await links.open()
    except OSError as exc:
        raise UsageError(f"cannot open the GCS MAVLink link ({exc.strerror or exc}) and no console answers at "
                         f"{cfg.cfg.http.bind}: is another ground station using the port?") from None
    try:
        ids = sorted(links.vehicles) if target == "all" else [target]
        deadline = time.monotonic() + min(args.timeout, 3.0)
        while time.monotonic() < deadline and not all(  # heartbeat and position before judging a vehicle
                (v := links.seen(i)) is not None and v.heartbeat_at is not None and v.position_at is not None
                for i in ids):
            await asyncio.sleep(0.1)  # polling what the datagram callback fills in
        verify = lambda aid, v: model.verify_vehicle(aid, v, time.monotonic())  # noqa: E731
        position = lambda v: v.enu(model.geometry.origin)  # noqa: E731
        try:
            return list(await asyncio.gather(*(links.command(i, args.action, verify, position, timeout_s=args.timeout)
                                               for i in ids)))
        except EmergencyError as exc:
            raise UsageError(str(exc)) from exc
    finally:
        links.close()
