# mdk-mav configuration: the keys to look at on a new vehicle.
# Every key is optional (a missing one takes its built-in default, the value shown here), and any key of
# configs/reference.yaml - which lists and explains all of them, including `preset: paper` for the paper's
# method - can be added. Validated once at start: an unknown key or a bad value is a one-line error.

link:
  connect: "udpin:127.0.0.1:14550" # pymavlink URL: udpin:, udpout:, tcp:, /dev/ttyX,baud (local only)
  sysid: 0                  # vehicle to follow; 0 = first autopilot heartbeat (set it on a multi-vehicle link)
  stream_hz: 50.0           # telemetry rate asked of the autopilot (MAV_CMD_SET_MESSAGE_INTERVAL)

gcs:
  extra_output: ""          # optional second output for the twin's messages, e.g. "udpout:192.168.1.20:14551"
  alert_after_s: 2.0        # the all-clear NOTICE after the twin agrees again for this long

state:
  motor_channels: auto      # motors m1..mN = servo channels 1..N, N from the vehicle's frame; or a list, e.g. [1, 2, 3, 4]
  pwm_min: 1000.0           # PWM that maps to motor 0.0
  pwm_max: 2000.0           # PWM that maps to motor 1.0

evolution:
  enabled: true             # false = a frozen twin (credibility still computed and sent)
  gamma: 0.9                # C below this: the twin is not credible (the GCS colour), evolution fine-tunes it

persist:
  state_dir: "~/.local/state/mdk-mav"   # evolved checkpoints live here (the systemd unit passes --state-dir)

log:
  level: info               # debug | info | warning | error
  json: auto                # auto (JSON lines when stderr is not a TTY: journald, files) | always | never
