"""A minimal, self-contained single-rig TOML for unit tests of hil (not a preset)."""

from __future__ import annotations

MINIMAL_SINGLE = """
[rig]
name = "unit"
kind = "single"
period_s = 0.005
node_id = 1

[plant]
cart_mass_kg = 1.0
gravity_mps2 = 9.81
[[plant.links]]
mass_kg = 0.1
length_m = 0.5
com_m = 0.25
inertia_kgm2 = 0.002

[servo]
bandwidth_hz = 30.0
accel_max_mps2 = 10.0
vel_max_mps = 1.0
velocity_gain_Ns_per_m = 200.0
force_max_N = 50.0

[rail]
stop_m = 0.45
limit_switch_m = 0.42
soft_limit_m = 0.35

[[encoders]]
name = "x"
unit = "m"
counts_per_unit = 100000.0

[[encoders]]
name = "theta"
unit = "rad"
counts_per_unit = 1591.5494309189535

[lqr]
q_diag = [10.0, 1.0, 100.0, 1.0]
r = 1.0

[safety]
theta_max_rad = 0.5
u_max_mps2 = 8.0
saturation_trip_s = 0.05
feedback_timeout_periods = 2
watchdog_ms = 50
"""

#: ``--set`` assignments that turn the loop-health policy off (docs/safety.md, "Loop
#: health"), for real-time test runs on a shared, loaded machine that are about something
#: else than deadlines. The tests of the policy itself never use them.
LOOP_HEALTH_OFF = (
    "safety.late_share_max=1",
    "safety.late_cycles_in_a_row=1000000",
    "safety.interval_slack_periods=1000",
)
#: Relaxed timing trips for the real-time tests on a loaded shared machine that are about
#: plumbing (signals, logs, live views), not deadlines: a 300 ms feedback timeout
#: (60 periods) and a 320 ms card watchdog. The rig's physics bounds both
#: (docs/rig-file.md: 1/2 u_max t^2 <= limit_switch_m - soft_limit_m), so they come with
#: more room on the rail and a lower command clamp: soft limit 0.1 m (0.26 m to the
#: switch), u_max 5 m/s^2 (a start at 0.05 rad peaks at 3.39 m/s^2), sqrt(2 * 0.26 / 5)
#: = 322 ms. For ``--set`` (``hil run``, ``hil sim``) or ``parse_assignment``.
RELAXED_TIMING = (
    "rail.soft_limit_m=0.1",
    "safety.u_max_mps2=5",
    "safety.feedback_timeout_periods=60",
    "safety.watchdog_ms=320",
)
#: :data:`RELAXED_TIMING` as ``RunOptions.assignments``.
RELAXED_ASSIGNMENTS = (
    ("rail.soft_limit_m", 0.1),
    ("safety.u_max_mps2", 5.0),
    ("safety.feedback_timeout_periods", 60),
    ("safety.watchdog_ms", 320),
)
