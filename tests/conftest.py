from pathlib import Path

import numpy as np
import pytest

# `make test` runs two pytest workers with `--dist loadgroup`. A test module that starts processes binds fixed ports:
# a SITL team on Zenoh base b uses b, b + agent id and b + 200 (the recorder), its vehicles MAVLink base m .. m + N.
# Modules whose ranges meet must never run at the same time, so each set below is one group (one worker, in turn);
# every other module that starts processes is a group of its own (its tests in order on one worker).
SHARED_PORTS = {
    "ports_zenoh_22k_23k": {"test_attacks", "test_attacks_disk", "test_duplicate_id", "test_sitl", "test_recorder_kill",
                          "test_replay", "test_degraded_links", "test_sitl_outdir"},
    "ports_zenoh_20k_mavlink_27k": {"test_autopilot_faults", "test_chaos_kill", "test_fuzz_services", "test_partition",
                                   "test_zenoh_tls_acl", "test_mavlink_signing", "test_solver_time_limit", "test_netem",
                                   "test_operator_takeover"},
    "ports_mavlink_14550_http_18k_25k": {"test_gcs_emergency", "test_gcs_browser", "test_gcs_server",
                                         "test_sitl_field_radar"},
}
_GROUP_OF = {m: g for g, mods in SHARED_PORTS.items() for m in mods}
_PROCESS_DIRS = {"integration", "deploy"}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        path = Path(str(item.fspath))
        group = _GROUP_OF.get(path.stem)
        if group is None and (path.parent.name in _PROCESS_DIRS or path.parent.name == "tests"):
            group = path.stem  # a module that may start processes: its tests stay together, in order
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
