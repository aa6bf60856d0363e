# cdpr-bridge robot configuration: the paper's straight rope layout (docs/kinematics.md), for reproduction.
# Fitted by least squares to the paper's Table 2 rows 2-5 (l6 excluded): 1.4 mm rms, 2.7 mm max.
# Warning: with straight routing every yaw winds all 8 ropes the same way; only 3-5 % of the
# workspace is wrench-feasible under gravity. Not for running the machine. Units are in every key or comment.
name: paper

geometry:
  # A_i, mm, fixed frame (origin at the centre of the floor anchor plane A5..A8)
  frame_anchors:
    - [-744.0,  327.0, 3034.0]
    - [ 744.0,  327.0, 3034.0]
    - [ 744.0, -327.0, 3034.0]
    - [-744.0, -327.0, 3034.0]
    - [-1501.0,  751.0, 0.0]
    - [ 1501.0,  751.0, 0.0]
    - [ 1501.0, -751.0, 0.0]
    - [-1501.0, -751.0, 0.0]
  # a_i, mm, platform frame (origin at the centre of the platform's lower face)
  platform_points:
    - [-504.0,  252.0, 334.0]
    - [ 504.0,  252.0, 334.0]
    - [ 504.0, -252.0, 334.0]
    - [-504.0, -252.0, 334.0]
    - [-504.0,  252.0, 0.0]
    - [ 504.0,  252.0, 0.0]
    - [ 504.0, -252.0, 0.0]
    - [-504.0, -252.0, 0.0]
  platform:
    size_mm: [1008.0, 504.0, 334.0]   # box a x b x h
    mass_kg: 8.0
    com_mm: [0.0, 0.0, 167.0]         # platform frame

workspace:                            # the box the pre-flight and workspace analysis use
  x_mm: [-300.0, 300.0]
  y_mm: [-400.0, 400.0]
  z_mm: [1200.0, 1800.0]
  angle_rad: 0.25                     # |alpha|, |beta|, |gamma| <= this

tension:
  min_n: 20.0
  max_n: 2000.0

loads:                                # wrench sets; every gated set must hold, all vertices together
  athlete:
    mass_kg: 80.0
    com_above_top_mm: 1000.0          # athlete's centre of mass above the platform's top face
  push:
    force_n: 500.0
    at: top_face
    directions: [+x, -x, +y, -y]
    gate: false                       # reported only, not a pre-flight gate

clearance_mm: 10.0                    # rope-rope closest approach allowed

ropes:
  l0_mm: [2200.0, 2200.0, 2200.0, 2200.0, 2900.0, 2900.0, 2900.0, 2900.0]  # free length at s = 0
  # rope speed limit, mm/s: 2 carriages x 2 (moving pulley) x 250 mm/s; the carriages bind first
  max_speed_mm_s: 1000.0

carriages:                            # rope i runs over carriages (nodes) 2i-1 and 2i; K = -2 each
  defaults:
    travel_mm: [0.0, 400.0]
    lead_mm: 10.0                     # ball-screw lead, mm per revolution
    counts_per_rev: 131072            # encoder counts per revolution
    max_speed_mm_s: 250.0
    max_accel_mm_s2: 5000.0
    lag_s: 0.02                       # first-order lag tau of the drive's position loop; the rest of the
                                      # drive model (delay_periods, interpolation, velocity_feed_forward)
                                      # keeps its defaults 0, linear, false (config/skatebot.yaml, docs/drive-model.md)
  overrides: {}                       # per node, e.g. {3: {travel_mm: [0, 350]}}
  # The platform pose (x y z mm, alpha beta gamma rad) at which the carriages are homed: the platform
  # sits in its jig there when homing method 35 (current position = home) runs, and each carriage's
  # home position is its allocated position at that pose (mid-travel split).
  home_pose: [0.0, 0.0, 1400.0, 0.0, 0.0, 0.0]
  rope_of_node: {1: 1, 2: 1, 3: 2, 4: 2, 5: 3, 6: 3, 7: 4, 8: 4,
                 9: 5, 10: 5, 11: 6, 12: 6, 13: 7, 14: 7, 15: 8, 16: 8}

bus:
  # No interface or channel here: a command is given its bus by --interface/--channel, by a
  # robot's own YAML (bus.interface, bus.channel) or by CAN_INTERFACE/CAN_CHANNEL.
  bitrate: 1000000                    # bit/s
  sync_period_ms: 10
  master_node_id: 127                 # node id of the master's heartbeat producer
  master_heartbeat_ms: 100
  missing_tpdo_limit: 3               # missing TPDOs in a row that make a fault

drives:
  expect_identity:
    vendor_id: 0x00000CDA
    product_code: 0x00402016
  heartbeat_ms: 100                   # producer on each drive; master's consumer timeout 2.5 x this
  timeouts_ms:
    sdo: 100
    boot: 3000
    enable: 1000
    homing: 30000
  homing:
    method: 35                        # 35: current position is home
    offset_mm: 0.0                    # added to every carriage's home position (carriages.home_pose)
  # allowed deviation from the drive's lag model, counts (13107 = 1 mm of carriage): the master
  # checks actual against its own first-order-lag model with this window; each drive's 0x6065
  # gets this plus the nominal lag at full speed, v_max * lag_s (250 mm/s * 0.02 s = 5 mm).
  following_error_window_counts: 13107
  following_error_timeout_ms: 20
  quick_stop_option: 6                # slow down on quick-stop ramp, stay in quick stop
  quick_stop_decel: per_cycle         # 0x6085 written every SYNC (RPDO2): the drives' own stop takes every carriage
                                      # to rest in one time from its speed then; fixed: once, from the path's peaks
  holding_brake: true                # the carriages hold by their brakes whenever a drive has no torque (a ball screw
                                      # back-drives under rope tension); false is refused on a real bus

fk:
  residual_converged_mm: 0.01         # FK reports converged only below this rms residual
  residual_alarm_mm: 0.25             # supervisor fault threshold (set from in-motion residuals)
