# Recipe W (docs/MODEL.md, docs/RESULTS.md "Table 3 on a real vehicle", 2026-12-19): the best MDK measured
# on held-out real ArduCopter flights logged at 10 Hz (0.91 / 0.84 of the better of persistence / constant
# velocity, one step / 0.5 s, 3 splits x 3 seeds; 0.92 / 0.85 over 6 seeds). Not the default: it was not
# checked on the simulated flights.
#
#   mdk-mav train flights/ -o vehicle.pt -c configs/real_10hz.yaml
model:
  formulation: damped       # residual on a per-channel damped constant-velocity prior
  taus: [1, 2, 5]           # history 16 samples (1.5 s at 10 Hz) instead of 61
  rollout: window           # multi-step predictions re-embed each predicted state
  dropout: 0.0
train:
  motor_loss_weight: 0.1    # the next motor output is the autopilot's decision, mostly noise at 10 Hz
  rollout_steps: 5          # 0.5 s of prediction loss at 10 Hz
  huber_delta: 1.0          # a GPS glitch does not steer the fit
  loss_weights: [0.1, 0.1, 0.8]   # reconstruction, linearity, prediction
  weight_decay: 0.01
  epochs: 8
