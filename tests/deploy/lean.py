"""The lean companion install, simulated: an environment in which every non-core package is unimportable."""
from __future__ import annotations

import os
from pathlib import Path

#: packages of the sim, bench and dev extras (and what they pull in) that the drone never has
NOT_ON_THE_DRONE = ("matplotlib", "mcap", "lz4", "PIL", "fontTools", "kiwisolver", "gurobipy", "highspy",
                    "psutil", "mavsdk", "MAVProxy", "clarabel", "hypothesis", "pytest", "shapely", "pynmeagps",
                    "aiohttp", "playwright")
SITE = Path(__file__).resolve().parent / "lean_site"


def lean_env(log: Path, base: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ if base is None else base)
    env["PYTHONPATH"] = os.pathsep.join([str(SITE)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["TRACKJAM_BLOCK"] = ",".join(NOT_ON_THE_DRONE)
    env["TRACKJAM_BLOCK_LOG"] = str(log)
    return env
