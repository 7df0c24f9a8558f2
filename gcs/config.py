"""`config/gcs.toml`: the operator console's configuration, parsed once at the entry point, validated strictly.

A console has no Zenoh listen endpoint by default, so it must connect to every
companion's endpoint and to the bridge's directly (peers do not route). Binding
the web server beyond loopback requires a token (refused at load otherwise).
"""
from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from companion.strict import format_validation_error, load_toml
from companion.mission import ConfigError, MissionIn, load_mission

Endpoint = Annotated[str, Field(min_length=1, max_length=200, pattern=r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ZenohIn(Strict):
    connect: Annotated[list[Endpoint], Field(min_length=1)]
    listen: list[Endpoint] = []
    #: the team's certificates (`trackjam certs`): mTLS presenting the "console" identity; endpoints must be tls/...
    tls_dir: str | None = None


class HttpIn(Strict):
    bind: Annotated[str, Field(pattern=r"^[^\s:]+:[0-9]{1,5}$")] = "127.0.0.1:8080"

    @property
    def host(self) -> str:
        return self.bind.rsplit(":", 1)[0]

    @property
    def port(self) -> int:
        return int(self.bind.rsplit(":", 1)[1])

    @field_validator("bind")
    @classmethod
    def _port(cls, v: str) -> str:
        if not 1 <= int(v.rsplit(":", 1)[1]) <= 65535:
            raise ValueError("port must be in 1..65535")
        return v

    @property
    def loopback(self) -> bool:
        host = self.host
        if host == "localhost":
            return True
        try:
            return ipaddress.ip_address(host).is_loopback
        except ValueError:
            return False  # a host name: it may resolve beyond loopback


class VehicleLinkIn(Strict):
    """One vehicle's emergency MAVLink link from the console host, independent of its companion.

    `url`: ``udpin:HOST:PORT`` (listen; several vehicles may share one, as PX4 SITL's GCS port 14550)
    or ``udpout:HOST:PORT`` (send to the vehicle's address).
    """

    agent_id: Annotated[int, Field(ge=1, le=255)]
    url: Annotated[str, Field(pattern=r"^(udpin|udpout):[^\s:]+:[0-9]{1,5}$")]
    system_id: Annotated[int, Field(ge=1, le=255)] | None = None  # default: agent_id
    component_id: Annotated[int, Field(ge=0, le=255)] = 1

    @property
    def sysid(self) -> int:
        return self.system_id or self.agent_id


class GcsConfigIn(Strict):
    mission: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$", min_length=1, max_length=64)]
    zenoh: ZenohIn
    http: HttpIn = HttpIn()
    token: Annotated[str, Field(min_length=16, max_length=200)] | None = None
    #: where the console writes the token it makes at start when `token` is not set (default: next to this
    #: file, `<name>.token`, owner-only); `gcs status|cmd|emergency` read it to go through the running console
    token_file: str | None = None
    #: serve without a token (loopback only): any local process may command the team
    no_token: bool = False
    #: host names (host:port) the page may be reached by besides the bind address (DNS-rebinding check)
    allowed_hosts: list[Annotated[str, Field(pattern=r"^[A-Za-z0-9.\-\[\]:]+:[0-9]{1,5}$")]] = []
    #: the feed is a recording (`trackjam replay`): the page is badged REPLAY and offers no commands
    replay: bool = False
    #: the mission (or scenario) file: area/geofence, obstacles, goal, R, Δt for the map; optional
    mission_file: str | None = None
    emergency: list[VehicleLinkIn] = []
    #: the team's agent ids, shown as cards before they are heard from; default: the emergency links' ids
    agents: list[Annotated[int, Field(ge=1, le=255)]] = []
    signing_key_file: str | None = None  # MAVLink 2 signing of the emergency links
    stale_after_s: Positive = 1.5  # no status for this long: the card is stale
    lost_after_s: Positive = 2.0  # ... and lost (at once when its liveliness token goes)
    command_timeout_s: Positive = 2.0  # one query round
    command_attempts: Annotated[int, Field(ge=1, le=10)] = 3
    push_rate_hz: Annotated[float, Field(gt=0, le=20)] = 4.0

    @model_validator(mode="after")
    def _checks(self) -> "GcsConfigIn":
        if not self.http.loopback and self.no_token:
            raise ValueError(f"no_token: http.bind {self.http.bind} is beyond loopback: a token is required")
        if self.lost_after_s <= self.stale_after_s:
            raise ValueError("lost_after_s must exceed stale_after_s")
        ids = [v.agent_id for v in self.emergency]
        if len(ids) != len(set(ids)):
            raise ValueError("emergency: an agent_id appears twice")
        return self


class GcsConfig:
    """The validated config plus what it refers to (mission, signing key), resolved next to the file."""

    def __init__(self, cfg: GcsConfigIn, mission: MissionIn | None, signing_key: bytes | None, path: Path) -> None:
        self.cfg, self.mission, self.signing_key, self.path = cfg, mission, signing_key, path

    @property
    def token_path(self) -> Path:
        return _resolve(self.path, self.cfg.token_file) if self.cfg.token_file else \
            self.path.parent / f"{self.path.stem}.token"

    @property
    def team(self) -> list[int]:
        return sorted(set(self.cfg.agents) | {v.agent_id for v in self.cfg.emergency})

    @property
    def zenoh_encrypted(self) -> bool:
        return all(e.startswith(("tls/", "quic/")) for e in self.cfg.zenoh.connect + self.cfg.zenoh.listen)

    @property
    def tls_dir(self) -> str | None:
        return None if not self.cfg.zenoh.tls_dir else str(_resolve(self.path, self.cfg.zenoh.tls_dir))

    def links(self) -> dict[str, object]:
        """What the page shows about link security: reflects the configuration."""
        return {"zenoh_encrypted": self.zenoh_encrypted, "mavlink_signed": self.signing_key is not None,
                "token": self.cfg.token is not None or not self.cfg.no_token,  # given, or made at start
                "http_bind": self.cfg.http.bind}


def _resolve(base: Path, p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else base.parent / q


def read_signing_key(path: Path) -> bytes:
    """The emergency links' MAVLink signing key (`companion.signing`, the companion's and bridge's reader)."""
    from companion.signing import SigningKeyError, load_signing_key

    try:
        return load_signing_key(path)
    except SigningKeyError as exc:
        raise ConfigError(f"signing_key_file: {exc}") from None


def parse(data: dict[str, object], path: Path) -> GcsConfig:
    try:
        cfg = GcsConfigIn.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {format_validation_error(exc, GcsConfigIn)}") from None
    mission = load_mission(_resolve(path, cfg.mission_file)) if cfg.mission_file else None
    if mission is not None and mission.mission != cfg.mission:
        raise ConfigError(f"{path}: mission {cfg.mission!r} differs from {mission.mission!r} in mission_file")
    key = read_signing_key(_resolve(path, cfg.signing_key_file)) if cfg.signing_key_file else None
    return GcsConfig(cfg, mission, key, path)


def load(path: str | Path) -> GcsConfig:
    p = Path(path)
    return parse(load_toml(p), p)


Action = Literal["land", "return"]
