"""The SAPIENT radar node's link (thin asyncio shell): TCP in, `schema.RadarScan` out through a callback.

The radar node (a SAPIENT ASM) connects to the companion, which listens at `[radar] listen`; each
connection gets its own `SapientDecoder`. A broken stream (an impossible length prefix) closes the
connection and the node reconnects; refusals are counted, never fatal.
"""
from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import Callable

from companion import schema
from companion.sensing.sapient import SapientDecoder

log = logging.getLogger(__name__)


class SapientServer:
    def __init__(self, listen: str, node_id: str, agent_id: int, on_scan: Callable[[schema.RadarScan], None]) -> None:
        host, _, port = listen.rpartition(":")
        self.host, self.port = host, int(port)
        self.node_id, self.agent_id, self.on_scan = node_id, agent_id, on_scan
        self.refused: Counter[str] = Counter()
        self.scans = 0
        self.connections = 0
        self._server: asyncio.AbstractServer | None = None

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._client, self.host, self.port)
        log.info("SAPIENT radar link listening on %s:%d for node %s", self.host, self.port, self.node_id)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        dec = SapientDecoder(node_id=self.node_id, agent_id=self.agent_id)
        try:
            while not dec.broken:
                data = await reader.read(65536)
                if not data:
                    break
                for scan in dec.feed(data):
                    self.scans += 1
                    self.on_scan(scan)
        except (ConnectionError, OSError) as exc:
            log.warning("SAPIENT radar link: %s", exc)
        finally:
            self.refused.update(dec.refused)
            writer.close()

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
