# The mock rig: every device is its mock_hw emulator on loopback. Most values are the defaults in
# code (spinemotion/config.py); this file spells them out so a lab can copy and edit it. Where the
# mock rig differs (it must run on a 2-core CI machine), the comment says so.
# Units: metres, radians, newtons, seconds.
rig: mock

zenoh:
  mode: peer
  hub: tcp/127.0.0.1:7447        # loopback only; multicast scouting stays off
  multicast_scouting: false

nodes:
  - name: recorder
    args: {out: runs/mock/session.mcap}
  # device emulators (mock_hw) and the drivers that talk to them over the real protocols
  - name: mock_phantom           # owns the phantom's bend (sim/phantom, sim/cmd/bend)
  - name: mock_kuka              # KUKA controller: FRI on UDP, Sunrise channel on TCP, arm + gelatin contact
    # ticks of 2.5 ms (two per 5 ms FRI period), the arm integrated at 0.83 ms, sim/probe at 200 Hz:
    # 1 ms ticks took ~40 % of a core of the two a CI machine has (a real controller: 1 ms).
    # stall_dump_ms: a cycle stalled 60 ms (the FRI client trips at 100 ms) writes every thread's
    # stack to logs/mock_kuka.log: rare 101 ms FRI link losses on a loaded VM are not explained yet
    args: {tick_s: 0.0025, substeps: 3, probe_publish_every: 2, stall_dump_ms: 60}
  - name: robot                  # the FRI client's 1 kHz loop, robot/state, robot/cmd/*
  - name: mock_us                # US machine: MJPEG on us.url's port, OpenIGTLink on igtl_port
    args: {source: bmode, igtl_port: 18944, screen_size: [640, 480]}
  - name: mock_tracker           # NDI Polaris on a pty (symlinked at tracker.url)
    args: {noise_m: 0.00015, noise_rad: 0.0003, occlusion_rate_hz: 0.0}
  - name: mock_ft                # CAN F/T sensor behind socketcand on ft.port
    args: {noise_N: 0.02, noise_Nm: 0.0005}
  - name: us
    restart: on-failure
  - name: tracker
    restart: on-failure
    args: {reply_format: bx}
  - name: ft
    restart: on-failure
    args: {tare_on_start: true}

robot:
  controller_host: 127.0.0.1     # the robot emulator
  fri_port: 30200
  sunrise_port: 30001
  send_period_s: 0.005            # 5 ms on the mock rig: CI machines share 2 cores (a real rig: 1 ms)
  state_decimation: 10
  realtime_priority: 50          # SCHED_FIFO for the FRI loop where allowed (the node logs if refused)

us:
  url: http://127.0.0.1:8090/stream.mjpg   # or igtl://127.0.0.1:18944 (then drop the roi)
  roi: [192, 112, 256, 256]       # where the emulated machine draws the B-mode image on its screen
  spacing: [0.00015, 0.00025]
  expected_rate_hz: 30

tracker:
  url: /tmp/spinemotion-mock/ndi-tracker   # the emulator's pty; socket://127.0.0.1:8765 for Vega-style TCP
  rate_hz: 50
  tools:
    - {name: probe}
    - {name: reference}

ft:
  interface: socketcand
  channel: can0
  host: 127.0.0.1
  port: 29536
  rate_hz: 250                   # PDO event timer 4 ms: above the 200 Hz robot loop here, and CI shares 2 cores (a real rig: 1000)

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

perception:
  # live tracking's DIS (medium) with patches every 4 px instead of 3: the flow, most of a tracked
  # frame's time, takes ~3/4 of its time on CI's 2 shared cores; six swings of a hold (eval hold)
  # tracks as well, 2 s bends (eval flow) 8 % worse (perception/README.md). A real rig: leave it out.
  dis_patch_stride: 4
  # the U-Net on every 6th tracked frame instead of every 3rd (the flow moves its mask in between):
  # perception took 28-31 % of a core against 35-36 % in interleaved bench pipeline runs, with the
  # same tracking accuracy (docs/live_tracking.md). A real rig: leave it out (3).
  track_segment_every: 6

safety:
  max_contact_force: 15.0
  workspace_min: [0.2, -0.5, 0.0]
  workspace_max: [0.9, 0.5, 0.8]
  max_joint_step: 0.002
  min_fri_quality: GOOD
  fri_timeout_s: 0.1
