# A real rig. Edit the device paths, addresses and calibration files for your lab; every other value
# falls back to the defaults in spinemotion/config.py. `spinemotion config configs/lab.yaml` shows the
# result and names any field it cannot accept. Units: metres, radians, newtons, seconds.
rig: lab

zenoh:
  mode: peer
  hub: tcp/127.0.0.1:7447        # nodes of this PC; remote monitors use configs/zenoh-remote.json5

nodes:
  - name: recorder
    args: {out: runs/lab/session.mcap}
  - name: robot                  # FRI client (1 kHz loop) + Sunrise channel; robot/state, robot/cmd/*
  - name: us
    restart: on-failure
  - name: tracker
    restart: on-failure
    args: {reply_format: bx, timeout_s: 0.5}
  - name: ft
    restart: on-failure
    args: {tare_on_start: false}  # tare from the scan protocol (ft/cmd/tare) with the probe in the air
  - name: perception             # segmentation, compounding of each sweep, L1 motion during tracking
  - name: fusion                 # waits for the scan's registration (fusion/cmd/load), then tracks s

robot:
  controller_host: 172.31.1.147  # KUKA Sunrise cabinet, KONI port
  fri_port: 30200                # UDP port this PC binds; set the same in the Sunrise application
  sunrise_port: 30001            # TCP command channel of the spinemotion Sunrise application
  send_period_s: 0.001
  state_decimation: 10
  realtime_priority: 80          # needs CAP_SYS_NICE (or rtprio in limits.conf); logged when refused
  cpu_affinity: [1]

us:
  url: device:0                  # V4L2/UVC grabber (e.g. Epiphan) on the US machine's video output
  roi: [420, 96, 1080, 864]      # x, y, width, height of the B-mode area in the grabbed picture
  spacing: [0.0000352, 0.0000694]  # m per pixel; from the scanner's depth setting (38 mm x 60 mm here)
  expected_rate_hz: 30
  latency_s: 0.0                 # temporal calibration result

tracker:
  url: /dev/ttyUSB0              # Polaris over USB-serial; a Vega is socket://<address>:8765
  baud: 115200
  rate_hz: 50
  tools:
    - {name: probe, rom_file: calib/probe_marker.rom}
    - {name: reference, rom_file: calib/reference_marker.rom}

ft:
  interface: socketcan
  channel: can0
  node_id: 1
  counts_per_newton: 1000.0
  counts_per_newton_metre: 20000.0

calibration:
  T_F_U: calib/T_F_U.json        # probe calibration
  T_O_R: calib/T_O_R.json        # hand-eye (tracker to robot base)
  T_C_O: calib/T_C_O.json        # CBCT volume to tracker (from the CBCT device)

scan:
  directions: [left_lateral, right_lateral, flexion]
  sweep_speed: 0.01
  contact_force: 5.0
  unattended: false              # the operator bends the phantom and confirms each pose

safety:
  max_contact_force: 15.0
  workspace_min: [0.3, -0.4, 0.05]
  workspace_max: [0.85, 0.4, 0.6]
  max_joint_step: 0.002
  min_fri_quality: GOOD
  fri_timeout_s: 0.1
