"""Every default of the project's configuration, in one place.

The numbers are the paper's Sec. Simulation Setup unless marked otherwise; the config
models (`companion.mission`, `companion.instances`, `sim_bridge.scenario`) and the simulated
world take their defaults from here, so a value cannot differ between the drone and the bench.
"""
from __future__ import annotations

import math

# --- Sec. Simulation Setup ---------------------------------------------------------------------------
DT_S = 1.0  # Δt
AREA_MIN_M = (0.0, 0.0, 0.0)  # 300 × 300 × 100 m, also the geofence
AREA_MAX_M = (300.0, 300.0, 100.0)
ETA = 0.2  # drag η of eq. PhiGamma
MASS_KG = 3.25  # m, target and agents
Q_DIAG = (1.0, 1.0, 1.0, 0.5, 0.5, 0.5)  # process noise Q
TARGET_V_MAX_M_S = 15.0
TARGET_U_MAX_N = 10.0
SMOOTHING = 0.01  # λ of eq. mission_objective
AGENT_V_MAX_M_S = 20.0
AGENT_U_MAX_N = 25.0
RADAR_RANGE_M = 20.0  # R
SIGMA_DIAG = (0.5, math.pi / 50, math.pi / 50)  # Σ of eq. measurement_model
WEIGHT = 1.0  # w1 = w2 = w3
HORIZON = 5  # T
PARTICLES = 1500
P0_DIAG = (2.0, 2.0, 2.0, 0.8, 0.8, 0.8)
MOTION_MODELS = ("p1",)  # the paper's single target model (eq. target_dynamics with P1's controls)

# --- not in the paper ----------------------------------------------------------------------------------
#: the drones' solver: the exact structured branch-and-bound; "scip" and "gurobi" are cross-checks
BACKEND = "bnb"
#: per-solve work budget of "bnb" in node QPs (deterministic, unlike a time limit); 0: exact. 150: the knee of
#: the regret on the stored companion-like instances (docs/planner.md "Budget"); no budget proves most 9-agent solves
QP_LIMIT = 150
TIME_LIMIT_S = 10.0
#: hard separation between the agents' plans (m), and the obstacle inflation: vehicle radius + tracking margin
MIN_SEPARATION_M = 5.0
VEHICLE_RADIUS_M = 0.5
OBSTACLE_MARGIN_M = 1.0
MIP_GAP = 1e-4
#: ε of P3's tie-break ε‖U‖² (per N², `P3Problem.tie_break`'s default): among tied optima the least control effort, so bnb, SCIP and
#: Gurobi return the same plan (docs/planner.md "Ties"); it moves the optimum by at most ε · 3T · u_max² (0.019 at
#: T = 10). With the budget's neighbourhood search the 9-agent bench team flies as well with it as without (six
#: seeds: 7.06 / 6.95 detections, 18.35 / 18.79 interference per step). 0: the paper's objective, with its ties
TIE_BREAK = 1e-6
#: re-seed the filter from a return far from every particle (docs/tracking.md); Fig. 4 unchanged over 10 seeds
RESEED = True
TARGET_MIP_GAP = 1e-9  # the simulated target's own P1: exact
GOAL_SIZE_M = (20.0, 20.0, 20.0)
ORIGIN = (35.1456, 33.4105, 150.0)  # lat, lon (deg), alt (m) of the ENU mission frame
#: what the airframe can do (the emulated autopilot's limits; the planner's bounds must stay within)
AIRFRAME_V_MAX_M_S = 20.0
AIRFRAME_A_MAX_M_S2 = 8.0  # the 3-D norm
AIRFRAME_V_MAX_UP_M_S = 5.0  # climb and sink rates (the emulated vehicles': sim_bridge/vehicle.py VehicleConfig)
AIRFRAME_V_MAX_DOWN_M_S = 3.0
#: the envelope in every agent plan (docs/planner.md "The airframe's envelope"): side count of the inscribed
#: polygons (8 or 16) and the acceleration prism's vertical half-height over a_max
AIRFRAME_ENVELOPE_IN_PLANS = True
AIRFRAME_ENVELOPE_SIDES = 16
AIRFRAME_ENVELOPE_A_Z_SHARE = 0.25
#: PX4 SITL port convention: instance k sends its API link to 14540 + k, its GCS link to 14550
MAVLINK_API_PORT_BASE = 14540
MAVLINK_GCS_PORT = 14550
ZENOH_PORT_BASE = 7447
#: the agents' point-mass model (companion.core.models): "zoh", its exact discretisation (positions agree with the
#: velocities, so a lagging vehicle can fly the plan: docs/tracker.md), or "euler", eq. PhiGamma as the paper writes it
AGENT_MODEL = "zoh"
#: the plan tracker (companion.tracking, docs/tracker.md), with feedforward where the autopilot takes it; the
#: autopilot's closed velocity loop per flavour (time constant, acceleration limit) as the emulated vehicles'
TRACKER_ENABLED = True  # flies the plans to p95 0.06 m against 0.81 m holding v_{t+1}: docs/tracker.md "SITL results"
TRACKER_FEEDFORWARD = True
TRACKER_TAU_PX4_S = 0.3
TRACKER_TAU_ARDUPILOT_S = 0.3
TRACKER_A_MAX_PX4_M_S2 = 8.0
TRACKER_A_MAX_ARDUPILOT_M_S2 = 8.0
TRACKER_BUDGET_S = 0.025  # wall time per solve; a solve over it holds the plan's next velocity for that tick
TRACKER_SOLVE_IN_THREAD = True  # real time: off the event loop (docs/tracker.md "In the companion")
TRACKER_VELOCITY_WEIGHT = 0.05  # the MPC's own (companion.tracking.mpc.MpcWeights)
#: a field radar's scan older than this at the step start is not used (s)
RADAR_MAX_AGE_S = 1.0
#: SITL's field radar path: companion i listens for its SAPIENT radar node on 127.0.0.1:(base + i)
RADAR_PORT_BASE = 5600
