"""Model credibility C(t) (paper section 3.2): prediction error and sequence consistency over a window.

All quantities are in the model's normalized units (z-scores): only differences of states enter
(y - y_hat, y(t) - y(t-1)), so normalizing reduces to dividing each channel by its stored std.

    Error(t) = 1/N  sum_{i<N}   ||y(t-i) - y_hat(t-i)||
    R(t)     = sum_{i<N-1} ||dy(t-i) - dy_hat(t-i)||  /  max(sum_{i<N-1} ||dy(t-i)||, (N-1) * min_motion)
    S(t)     = clip(1 - R(t) / seq_scale, 0, 1)
    C(t)     = clip(alpha * (1 - min(1, Error(t) / error_scale)) + (1 - alpha) * S(t), 0, 1)

with dy(t) = y(t) - y(t-1). The paper's dy_hat is ambiguous; the default ("increment") is the increment a
one-step predictor actually claims, dy_hat(t) = y_hat(t) - y(t-1), so that R is the window's error
relative to the motion (R = 1 for a persistence forecast, 0 for a perfect one). "trend" is the literal
reading dy_hat(t) = y_hat(t) - y_hat(t-1), blind to a constant bias. A ratio of sums instead of the
paper's mean of ratios keeps S finite and meaningful in hover (dy ~ 0 at single samples).

Raw normalized errors of a good twin (0.05 - 0.6) would put C below any useful gamma all the time, so
both terms are scaled by the twin's own error level on its validation flights (``scales_from_model``):
error_scale = error_k * mean val ||y - y_hat|| and seq_scale = seq_k * (mean val ||y - y_hat|| / mean
val ||dy||). docs/CREDIBILITY.md has the calibration.

Horizon (opt-in, ``credibility.horizon`` H > 1, not in the paper): the Error term compares y(t) with the
H-step prediction made at t-H by ``model.rollout`` fed with the recorded motors up to t-1
(``horizon_predictions``), scaled by the model's H-step validation error level (``horizon_error_level``,
stored in meta by ``store_horizon_level``) or a configured number. S stays one-step. A one-step error is
mostly sensor noise; over H steps a changed dynamics (wind, a weak rotor) accumulates while the twin's
rollout stays close in nominal flight.

The package: formulas.py (the pure formulas above and the channel selections), scales.py (what the scales
are made of, from the model: z-score, validation levels, the H-step predictions and their level),
meter.py (``CredibilityMeter``, the O(1) streaming form the twin updates per sample), noise.py (the
sensor-noise floor), envelope.py (the training envelope), ground.py (the ground gate), detector.py (the
change detectors that raise the WARNING), rolling.py (a rolling mean).
"""
