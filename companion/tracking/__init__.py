"""Fly the plan: the plan's continuous-time profile (`reference`), an MPC over the autopilot's velocity loop (`mpc`),
the sans-I/O tracker (`tracker`). Import from the modules: the package itself imports nothing."""
