# mdk-mav configuration reference: every key, with its built-in default and what it does.
# configs/default.yaml is the short file an operator starts from; any key of this file can be added to it.
# Every key is optional: a missing key takes the value shown here (each section declares its defaults in
# mdk_mav/settings/<owner>.py, one file per package that reads it, and mdk_mav/config.py composes them; a
# test keeps this file equal to them). Validated once at start: an unknown key or a bad value is a
# one-line error naming it.
#
# Operator keys and research keys: a key whose comment starts with [research] selects a method variant -
# the paper's method (preset paper) or an ablation docs/MODEL.md / docs/CREDIBILITY.md measures - not a
# value set for a vehicle; the defaults are the variants chosen there. Its field is declared research=True
# in its section's file (mdk_mav/settings/<owner>.py); configs/default.yaml never holds one. A run
# whose research keys differ from these defaults (your file, --preset paper) names them in one info line at
# start (config_research_keys).

# preset: a named set of values applied over these defaults and under your own keys (a key you set wins).
#   none  = this project's defaults, as below
#   paper = the paper's method wherever the defaults extend it (docs/CREDIBILITY.md, docs/MODEL.md):
#           credibility.horizon 1, credibility.ground_gate false, credibility.calibration off,
#           credibility.detector window, credibility.noise_floor false, credibility.versus_prior off,
#           evolution.loss mse,
#           evolution.trigger_after_s 0, evolution.probation_s 0, evolution.guard_horizon false,
#           model.formulation absolute, model.extras [] (the 10-D state), model.rollout latent,
#           model.dropout 0.2, train.rollout_steps 1, train.airborne_only false, train.val_split time,
#           train.gate off, train.loss_weights 1/3 each, train.motor_loss_weight 1, train.huber_delta 0,
#           train.weight_decay 0 (the keys marked "paper:" below).
# `--preset NAME` on the command line overrides this key.
preset: none                # none | paper

# ---- the operator's keys (also in configs/default.yaml) come first in each section ------------------------

link:                       # live MAVLink link (`mdk-mav run`)
  connect: "udpin:127.0.0.1:14550" # pymavlink URL: udpin:, udpout:, tcp:, /dev/ttyX,baud (local only)
  sysid: 0                  # vehicle sysid to follow; 0 = first autopilot heartbeat seen
  stream_hz: 50.0           # requested rate of ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW
  compid: 191               # our component id (MAV_COMP_ID_ONBOARD_COMPUTER)
  vehicle_compid: 0         # with sysid: the vehicle's component (1 = autopilot), a hard pin; 0 = the one that streams
  peer: ""                  # udpin: the vehicle's / router's IPv4:PORT, the only source taken and answered; "" = first seen
  heartbeat_timeout_s: 30.0 # wait this long for the autopilot heartbeat before retrying
  stale_s: 2.0              # no telemetry for this long -> link 'stale'
  retry_backoff_s: [1.0, 30.0]     # reconnect backoff: first, max seconds
  relock_s: 2.0             # locked vehicle silent this long while another autopilot streams -> follow it
  signing_key_file: ""      # MAVLink 2 signing key file (64 hex digits or a passphrase); "" = off (docs/DEPLOY.md)

gcs:                        # what the GCS sees
  extra_output: ""          # optional second output, e.g. "udpout:127.0.0.1:14551"
  alert_after_s: 2.0        # credibility.detector window: WARNING when C stays below evolution.gamma this long;
                            # either detector: the all-clear NOTICE after this long clear
  send_hz: 5.0              # NAMED_VALUE_FLOAT rate
  critical_after_failures: 3      # CRITICAL after this many evolutions in a row that fail to recover C
  statustext_min_interval_s: 2.0  # at most one STATUSTEXT per kind per interval

state:                      # state assembly: MAVLink messages -> 10-D samples on a fixed-rate grid
  motor_channels: auto      # servo channels of motors m1..mN (4..8), or auto = 1..N with N from the vehicle's
                            # frame: HEARTBEAT MAV_TYPE, FRAME_CLASS, CA_ROTOR_COUNT; 4 + a warning when undeclared
  pwm_min: 1000.0           # PWM that maps to motor 0.0
  pwm_max: 2000.0           # PWM that maps to motor 1.0
  rate_hz: auto             # grid rate in Hz, or "auto" = median rate of the slowest of the three streams
  max_rate_hz: 50.0         # cap for "auto"
  max_staleness_s: 0.5      # a field older than this is stale; a grid point with a stale field is dropped
  gap_s: 1.0                # no usable sample for this long -> new segment (never interpolated across)
  position_source: auto     # auto | local (LOCAL_POSITION_NED) | global (GLOBAL_POSITION_INT, flat-earth NED)
  sysid: 0                  # vehicle to lock onto in a log; 0 = first autopilot seen

persist:
  state_dir: "~/.local/state/mdk-mav"   # evolved checkpoints live here
  save_every: 5             # save the evolved model every K accepted evolutions (and on SIGTERM)
  keep: 3                   # evolved checkpoints kept
  # poisoning guard (docs/DEPLOY.md): an evolution is saved only after its probation, and only if it predicts
  # the stored reference set (this vehicle's nominal samples, reference.npz) at most (1 + max_drift) x as badly
  max_drift: 3.0            # as the base model does (a motor-fault adaptation measured 2.4)
  max_below_increase: 0.05  # ... and a frozen twin with it has at most 5 points more of the reference below gamma
  reference_samples: 600    # nominal samples (C >= evolution.gamma, before any evolution) in the reference set
  max_saves_per_hour: 6     # saves per hour at most (counted in audit.jsonl, across restarts)
  retry_s: 30.0             # a failed save (full disk) is retried after this, doubling up to 16x

log:
  level: info               # debug | info | warning | error
  json: auto                # auto (JSON lines when stderr is not a TTY: journald, files) | always | never
  stats_every_s: 30.0       # periodic stats line (0 = none)

evolution:
  enabled: true             # false = a frozen twin (credibility still computed)
  gamma: 0.9                # fine-tune when C < gamma
  cooldown_s: 5.0           # at most one trigger per cooldown
  lr0: 0.001                # eta = lr0 * gamma / (C + eps), capped at lr_cap
  lr_cap: 0.01              # upper bound on the adaptive learning rate
  eps: 0.000001             # the epsilon in lr0 * gamma / (C + eps)
  smoothing: 0.7            # lambda: theta = lambda theta_new + (1 - lambda) theta_old
  steps: 20                 # Adam steps per fine-tune
  holdout_fraction: 0.25    # newest part of the window held out to accept or roll back new weights
  min_gain: 0.0             # keep new weights only if they lower the held-out one-step MSE by this fraction ...
  background: true          # fine-tune in a worker thread (live); replay runs it inline
  # beyond the paper (preset paper switches them back):
  guard_horizon: true       # [research] ... and do not raise the held-out H-step error (credibility.horizon > 1); paper: false
  trigger_after_s: 1.0      # C must stay below gamma this long before a trigger; paper: 0 (at once)
  loss: train               # [research] fine-tune on: train = the model's training loss on the window | mse = one-step MSE; paper: mse
  probation_s: 5.0          # the old model keeps predicting this long after a swap; the worse one goes (0 = off); paper: 0

credibility:
  window: 80                # N samples in the rolling window
  alpha: 0.5                # C = alpha (1 - Error) + (1 - alpha) S
  channels: pose            # [research] pose (x y z roll pitch yaw) | all (10 channels)
  error_scale: model        # Error is divided by this; "model" = the twin's validation error level
  error_k: 12.0             # error_scale "model" = error_k * the twin's mean validation error (docs/CREDIBILITY.md)
  seq_scale: model          # S = 1 - R / seq_scale, R = sum||dy - dy_hat|| / sum||dy||; "model" = seq_k * validation R
  seq_k: 15.0               # seq_scale "model" = seq_k * the twin's validation error-to-motion ratio
  seq_mode: increment       # [research] dy_hat: increment = y_hat(t) - y(t-1) (what a one-step twin claims) | trend = y_hat(t) - y_hat(t-1) (the literal formula, blind to a constant bias)
  min_motion: 0.001         # floor on the window's mean ||dy|| (normalized) so S stays meaningful in hover
  # beyond the paper (preset paper switches them back):
  horizon: 15               # H-step term: the rollout prediction made H samples back; paper: 1 (one-step Error only)
  horizon_mode: combined    # [research] combined: Error term = max(one-step, H-step), each over its scale | replace: H-step only
  horizon_window: 30        # samples the H-step error is averaged over (0 = window); shorter reacts faster
  horizon_channels: position      # [research] H-step error over x y z (position) | same = `channels`
  horizon_error_scale: model      # "model" = horizon_error_k * the twin's H-step validation level, or a number
  horizon_error_k: 25.0     # multiple of the H-step validation error level (docs/CREDIBILITY.md)
  ground_gate: true         # [research] no scoring / evolution on the ground, at take-off and touchdown; paper: false
  ground_idle: 0.12         # on ground when every motor output (scaled 0..1) is at or below this (armed spin) ...
  ground_height_m: 0.5      # ... or the vehicle is less than this above where the motors were last idle
  max_tilt_deg: 60.0        # ... or tipped past this with the motors running (until they idle: a tip-over)
  max_speed_m_s: 30.0       # ... or the position moved faster than this (an EKF reset, a GPS glitch) ...
  jump_hold_s: 1.0          # ... within this long of the jump
  calibration: model        # [research] model = the scales `train` / `calibrate` stored in the checkpoint (held-out
                            # nominal flights within the false-alarm budget); off = k x validation level; paper: off
  false_alarms_per_hour: 1.0      # calibration budget: false WARNINGs per hour of nominal airborne flight
  calibration_margin: 1.2   # the calibrated scales x this (room for flights unlike the held-out ones)
  detector: cusum           # [research] what raises the WARNING: cusum = a CUSUM on the per-sample H-step error (in units of
                            # its validation mean), at once when it reaches cusum_h | window = C below
                            # evolution.gamma for gcs.alert_after_s; paper: window. C is sent either way
  noise_floor: true         # [research] the one-step Error term without the sensor noise beyond the training level
                            # (the checkpoint's envelope; docs/CREDIBILITY.md "Sensor noise"); paper: false
  cusum_k: 2.0              # CUSUM reference: the error it forgets per sample (2 x the validation mean)
  cusum_h: model            # CUSUM threshold; model = chosen by train / calibrate on held-out flights, else 171.5
  versus_prior: cap         # [research] cap = C <= 1 - (1 - prior_c) rho, rho = the window's one-step error / the twin's
                            # kinematic prior's (twin/prior.py): worse than its prior is C < gamma | cap_h = also
                            # the H-step ratio | off = the paper's C; paper: off
  prior_c: 0.9              # C of a twin exactly as good as its prior (0.9 = gamma: worse than the prior is C < gamma)

model:                      # the twin's model (used by `train`; a checkpoint carries its own copy)
  kind: mdk                 # mdk | koopman | lstm | gru | bilstm | bigru | dmdc | persistence | constvel
  taus: [1, 5, 20]          # delay tau_i of each embedding layer, in samples
  lengths: [4, 4, 4]        # embedding length N_i of each layer
  latent: 64                # Koopman latent size per layer
  hidden: 64                # encoder/decoder hidden width
  dropout: 0.0              # encoder dropout; paper: 0.2 (Table 1; lost on held-out flights, docs/MODEL.md)
  fusion: softmax           # [research] softmax (w_i >= 0, sum 1) | free (unconstrained w_i) | concat (192-wide decoder input)
  rnn_window: 20            # past samples seen by the LSTM/GRU baselines
  rollout: window           # [research] MDK/Koopman multi-step: window = re-embed each predicted state (the live H-step on the
                            # numpy kernel, model/rollout.py) | latent = K_x z + K_u u from one encoding; paper: latent
  extras: [att_target, rates, velocity]   # [research] the control loop's signals read beside the state (layout.EXTRA_GROUPS:
                            # att_target rates rates_target velocity); `train` keeps those every training log
                            # carries and the checkpoint records them; [] = the 10-D state only; paper: []
  extras_in: both           # [research] where att_target / rates_target enter: both | embedding (encoder) | control (K_u)
  prior: last_step          # [research] the (damped) prior's step: last_step | measured = damped, mixed per channel with the
                            # step the measured velocity / body rates give (needs those extras)
  # beyond the paper (preset paper switches it back):
  formulation: damped       # [research] damped (the relative window, target = residual on constant velocity with the prior's
                            # velocity scaled per channel by a factor fitted on the training data) | kinematic
                            # (undamped) | relative (increments: a residual on persistence) | absolute; paper: absolute

train:                      # `mdk-mav train`
  epochs: 30                # maximum epochs (early stopping usually ends sooner)
  batch_size: 32            # paper Table 1
  lr: 0.001                 # paper Table 1 (Adam)
  val_fraction: 0.15        # fraction of the flights (val_split flights) or of each flight's end (time) held out
  patience: 5               # early stopping on validation loss
  seed: 0                   # torch/numpy seed: same data + seed -> same model
  loss_weights: [0.1, 0.1, 0.8]   # reconstruction, linearity, prediction; paper: 1/3 each
  threads: 1                # torch threads (1: small nets, no gain from more; 0 = torch default)
  # beyond the paper (preset paper switches it back):
  rollout_steps: 5          # MDK/Koopman: L3 averaged over this many latent Koopman steps; paper: 1 (one-step)
  airborne_only: true       # [research] train on nominal airborne samples only (same gate as credibility.ground_gate); paper: false
  exclude_margin_s: 2.0     # ... and not this long before a tip-over or a position jump
  val_split: flights        # [research] flights = whole held-out flights (>= 2 logs) | time = each flight's tail; paper: time
  # fleet runs (`mdk-mav train --stream`, and every torchrun rank; README "Training on a fleet"):
  cache: true               # keep assembled segments in the cache (key: file content + state config + version)
  cache_dir: ""             # "" = $XDG_CACHE_HOME/mdk-mav/segments (~/.cache/mdk-mav/segments)
  jobs: 0                   # processes assembling logs not yet cached (0 = one per CPU core)
  chunk_samples: 100000     # samples loaded and shuffled at a time: bounds memory whatever the fleet's size
  gate: rollout             # [research] rollout = shrink each pose channel's learned residual towards the prior (persistence
                            # | constant velocity) by a factor in 0..1 chosen on the validation data | off; paper: off
  motor_loss_weight: 0.1    # weight of the motor channels in the training loss (pose channels: 1); paper: 1
  huber_delta: 1.0          # > 0: Huber loss, linear beyond this many target stds (GPS glitches) | 0 = squared; paper: 0
  input_noise: 0.0          # [research] > 0: Gaussian noise (input z-scores) on the training inputs | 0 = off
  select_horizon: 0         # [research] > 0: best epoch on the validation pose MSE of rollouts this long | 0 = one-step
  attitude_loss_weight: 1.0 # weight of roll/pitch/yaw in the training loss relative to the positions
  weight_decay: 0.01        # > 0: AdamW weight decay (every training mode) | 0 = Adam; paper: 0
