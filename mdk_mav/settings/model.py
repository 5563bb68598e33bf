"""The ``model`` section: which forecaster and how it is built (mdk_mav/model/).

Declared here, beside the code that reads it; mdk_mav/config.py composes it into ``Config``. A checkpoint
carries its own copy (model/checkpoint.py).
"""

from __future__ import annotations

from dataclasses import dataclass

from mdk_mav.settings.base import _f


@dataclass
class ModelConfig:
    kind: str = _f("mdk", choices=("mdk", "koopman", "lstm", "gru", "bilstm", "bigru", "dmdc", "persistence",
                                   "constvel", "generic"))
    # damped: a residual on the per-channel damped constant-velocity prior (docs/MODEL.md "Which is the
    # default": chosen 2026-12-24 on held-out manoeuvres and the real Erle / CUAV flights); paper: absolute
    formulation: str = _f("damped", choices=("relative", "absolute", "kinematic", "damped"), research=True)
    taus: list[int] = _f([1, 5, 20])
    lengths: list[int] = _f([4, 4, 4])
    latent: int = _f(64, min=1)
    hidden: int = _f(64, min=1)
    dropout: float = _f(0.0, min=0.0, max=0.95)  # the paper's 0.2 lost on held-out flights (preset paper)
    fusion: str = _f("softmax", choices=("softmax", "free", "concat"), research=True)
    rnn_window: int = _f(20, min=1)
    # MDK/Koopman multi-step predictions: "latent" = encode once, then K_x z + K_u u (the paper); "window" =
    # re-embed each predicted state like the other models (the window-feedback rollout)
    rollout: str = _f("window", choices=("latent", "window"), research=True)
    # the control loop's signals the model reads beside the state (layout.EXTRA_GROUPS: att_target, rates,
    # rates_target, velocity; [] = the paper's 10-D input). The state stays what is predicted and scored.
    # `train` keeps those every training log carries and records them in the checkpoint (model.extras).
    extras: list[str] = _f(["att_target", "rates", "velocity"], research=True)
    # where the setpoint groups (att_target, rates_target) enter the MDK: the encoder's delay embedding, the
    # Koopman control u next to the motors (K_u), or both; rates and velocity are state: the embedding
    extras_in: str = _f("both", choices=("both", "embedding", "control"), research=True)
    # the kinematic / damped prior's increment: last_step = the last step (x beta for damped) | measured =
    # for damped, per channel a least-squares mix of the last step and the step the measured rates give
    # (velocity x dt, body rates x dt; needs the rates / velocity extras), the last step alone where a row
    # has no measurement (a predicted one)
    prior: str = _f("last_step", choices=("last_step", "measured"), research=True)
