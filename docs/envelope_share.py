"""Share of in-process agent steps beyond the airframe, from `trackjam experiment` run directories.

    python docs/envelope_share.py RUN_DIR...   (docs/results.md, "The airframe's envelope")

Each agent's recorded states are where its adopted plans put it; per step t → t+1: the horizontal
speed ‖v_xy‖ and v_z of v_{t+1}, and the acceleration at the step's start a_t = u_t/m − c v_t, u_t
recovered from the two velocities by the model's velocity row (`PointMassModel.controls_of`), i.e.
the largest acceleration of the step for the "zoh" model (docs/planner.md, "The airframe's envelope").
The limits are the default `[airframe]` (the in-process runner plans with it).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from companion import defaults as D
from companion.core.models import PointMassModel

TOL = 1e-6


def main(dirs: list[str]) -> None:
    m = PointMassModel(D.DT_S, D.ETA, D.MASS_KG, "zoh")
    total = np.zeros(4, dtype=int)
    for d in dirs:
        rec = json.loads((Path(d) / "recording.json").read_text())
        v = np.asarray(rec["agent_states"], float)[:, :, 3:6]  # (K, N, 3)
        u = (v[1:] - m.phi * v[:-1]) / m.gamma
        a = u / m.mass - m.drag_per_s * v[:-1]
        nxt = v[1:]
        counts = np.array([
            nxt.shape[0] * nxt.shape[1],
            int(np.sum(np.linalg.norm(nxt[..., 0:2], axis=-1) > D.AIRFRAME_V_MAX_M_S + TOL)),
            int(np.sum((nxt[..., 2] > D.AIRFRAME_V_MAX_UP_M_S + TOL) | (nxt[..., 2] < -D.AIRFRAME_V_MAX_DOWN_M_S - TOL))),
            int(np.sum(np.linalg.norm(a, axis=-1) > D.AIRFRAME_A_MAX_M_S2 + TOL)),
        ])
        total += counts
        print(f"{d}: {counts[0]} steps; |v_xy| > v_max {counts[1] / counts[0]:.1%}; v_z beyond "
              f"{counts[2] / counts[0]:.1%}; |a| > a_max {counts[3] / counts[0]:.1%}")
    n = total[0]
    print(f"all: {n} steps; |v_xy| > v_max {total[1] / n:.1%}; v_z beyond {total[2] / n:.1%}; "
          f"|a| > a_max {total[3] / n:.1%}")


if __name__ == "__main__":
    main(sys.argv[1:])
