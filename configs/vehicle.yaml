# A twin of the vehicle (issue 21, RESEARCH_VEHICLE.md, measured 2026-12-23): the damped kinematic prior, the
# control loop's signals as inputs, recipe W's multi-step training, and a C that is below gamma whenever the
# twin predicts worse than its own prior. Trained on ONE simulated manoeuvre it beats the better of
# persistence / constant velocity on the other manoeuvres (0.75-0.83 one step, 0.24-0.53 at 0.5 s on six
# of eight held-out families) and uses its motors as the vehicle does (0.6-1.1x the mixer's roll / pitch
# response); on the real Erle flights 0.80 / 0.68, on the CUAV quad 0.87 / 0.85. For 10 Hz logs add
# model.taus [1, 2, 5] (configs/real_10hz.yaml). Needs logs / links that carry the extras (helper "data":
# Segment.E); without them the model reads their training mean and loses what they bring.
#
#   mdk-mav train flights/ -o vehicle.pt -c configs/vehicle.yaml
model:
  formulation: damped       # residual on a per-channel damped constant-velocity prior
  extras: [att_target, rates, velocity]   # + rates_target where logged (RATE.*Des; ATTITUDE_TARGET)
  extras_in: both           # setpoint errors in the embedding, roll / pitch setpoints in u next to the motors
  rollout: window           # multi-step predictions re-embed each predicted state
  dropout: 0.0
train:
  motor_loss_weight: 0.1    # the next motor output is the autopilot's decision
  rollout_steps: 5          # multi-step prediction loss
  huber_delta: 1.0
  loss_weights: [0.1, 0.1, 0.8]   # reconstruction, linearity, prediction
  weight_decay: 0.01
credibility:
  versus_prior: cap         # C <= 1 - (1 - prior_c) x (window error / the prior's): worse than the prior is C < gamma
