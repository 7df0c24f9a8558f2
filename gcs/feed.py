"""The console's Zenoh side: one subscriber of `trackjam/<mission>/**` and of the liveliness tokens, into the model.

A console has no listen endpoint by default, so the session connects to every
companion's endpoint and to the bridge's (peers do not route). Samples are
handed to the event loop by `companion.zenoh_io.to_loop`; the model runs on the
loop only.
"""
from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

from companion import schema
from gcs.config import GcsConfig
from gcs.model import TeamModel, geometry_from_mission

log = logging.getLogger(__name__)


def new_model(config: GcsConfig) -> TeamModel:
    c = config.cfg
    model = TeamModel(c.mission, stale_after_s=c.stale_after_s, lost_after_s=c.lost_after_s)
    if config.mission is not None:
        model.geometry = geometry_from_mission(config.mission)
    for aid in config.team:
        model.agent(aid)
    model.signing = config.signing_key is not None
    model.links = {v.agent_id for v in c.emergency}
    model.replay = c.replay
    return model


class FeedError(RuntimeError):
    """The Zenoh session could not be opened (bad or unusable endpoint); the message says which."""


class ZenohFeed:
    """Open session + subscribers; `session` is also what commands are sent on."""

    def __init__(self, config: GcsConfig, model: TeamModel, now: Callable[[], float] = time.monotonic) -> None:
        self.config, self.model, self.now = config, model, now
        self.session: Any = None
        self._handles: list[Any] = []

    def open(self, loop: asyncio.AbstractEventLoop) -> None:
        from companion.zenoh_io import open_session, to_loop

        z = self.config.cfg.zenoh
        m = self.config.cfg.mission
        try:
            self.session = s = open_session(z.listen, z.connect, tls_dir=self.config.tls_dir, tls_name="console",
                                            mission=m)
        except Exception as exc:  # zenoh raises its own ZError for a bad or busy endpoint
            raise FeedError(f"cannot open the Zenoh session (listen {z.listen}, connect {z.connect}): {exc}") from exc
        self._handles.append(s.declare_subscriber(f"{schema.KEY_PREFIX}/{m}/**", to_loop(loop, self._on_sample)))
        self._handles.append(s.liveliness().declare_subscriber(schema.keys.alive_all(m), to_loop(loop, self._on_alive),
                                                               history=True))

    def _on_sample(self, key: str, data: bytes, is_put: bool) -> None:
        if is_put:
            self.model.on_sample(key, data, self.now())

    def _on_alive(self, key: str, data: bytes, is_put: bool) -> None:
        try:
            aid = int(key.rsplit("/", 1)[1])
        except ValueError:
            self.model.dropped += 1
            return
        if 1 <= aid <= 255:
            self.model.on_alive(aid, is_put, self.now())

    def close(self) -> None:
        from companion.zenoh_io import close_session

        close_session(self.session, self._handles)
        self.session = None
