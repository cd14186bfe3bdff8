# The mock rig: every device is its mock_hw emulator on loopback. These values are the defaults in
# code (spinemotion/config.py); this file spells them out so a lab can copy and edit it.
# Units: metres, radians, newtons, seconds.
rig: mock

zenoh:
  mode: peer
  hub: tcp/127.0.0.1:7447        # loopback only; multicast scouting stays off
  multicast_scouting: false

nodes:
  - name: recorder
    args: {out: runs/mock/session.mcap}

robot:
  controller_host: 127.0.0.1     # the robot emulator
  fri_port: 30200
  sunrise_port: 30001
  send_period_s: 0.001
  state_decimation: 10

us:
  url: http://127.0.0.1:8090/stream.mjpg
  spacing: [0.00015, 0.00025]
  expected_rate_hz: 30

tracker:
  url: socket://127.0.0.1:8765
  rate_hz: 50
  tools:
    - {name: probe}
    - {name: reference}

ft:
  interface: socketcand
  channel: can0
  host: 127.0.0.1
  port: 29536

phantom:
  anatomy: procedural
  seed: 0
  max_lateral_deg: 20
  max_flexion_deg: 15

scan:
  directions: [left_lateral, right_lateral, flexion]
  sweep_speed: 0.01
  contact_force: 5.0
  unattended: true

safety:
  max_contact_force: 15.0
  workspace_min: [0.2, -0.5, 0.0]
  workspace_max: [0.9, 0.5, 0.8]
  max_joint_step: 0.002
  min_fri_quality: GOOD
  fri_timeout_s: 0.1
