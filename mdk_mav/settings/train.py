"""The ``train`` section: the offline training pipeline (mdk_mav/training/).

Declared here, beside the code that reads it; mdk_mav/config.py composes it into ``Config``.
"""

from __future__ import annotations

from dataclasses import dataclass

from mdk_mav.settings.base import _f


@dataclass
class TrainConfig:
    epochs: int = _f(30, min=1)
    batch_size: int = _f(32, min=1)
    lr: float = _f(1e-3, min=0.0)
    val_fraction: float = _f(0.15, min=0.0, max=0.9)
    patience: int = _f(5, min=1)
    seed: int = _f(0)
    loss_weights: list[float] = _f([0.1, 0.1, 0.8])  # the paper: 1/3 each (preset paper)
    # 1 by default: these nets are too small to gain from a 2nd thread, and on a busy 2-core board two
    # OpenMP threads made training 28-50x slower (bench/paper.py runs); 0 = torch default
    threads: int = _f(1, min=0)
    rollout_steps: int = _f(5, min=1)  # MDK/Koopman: prediction loss over this many latent steps (1 = paper)
    # train only on nominal airborne samples (mdk_mav.state.segments), and not within exclude_margin_s
    # before a tip-over or a position jump; False = every assembled sample (the paper)
    airborne_only: bool = _f(True, research=True)
    exclude_margin_s: float = _f(2.0, min=0.0)
    # validation on whole held-out flights ("flights": val_fraction of the logs, at least one, when there
    # are two or more) or on the last val_fraction of each flight ("time": leaks the flight's conditions)
    val_split: str = _f("flights", choices=("flights", "time"), research=True)
    # fleet runs (`train --stream`, torchrun; training/data.py, loop.py): the assembled-segment cache
    # (state/cache.py; "" = $XDG_CACHE_HOME/mdk-mav/segments), the assembly processes (0 = one per core)
    # and the samples streamed per chunk (bounds the memory: ~0.5 kB per sample for the MDK's inputs)
    cache: bool = _f(True)
    cache_dir: str = _f("")
    jobs: int = _f(0, min=0)
    chunk_samples: int = _f(100000, min=100)
    # after training, shrink each pose channel's learned residual towards the formulation's prior
    # (persistence / constant velocity) by a factor chosen on the validation flights (training/gate.py);
    # "off" = the network's output as is (the paper)
    gate: str = _f("rollout", choices=("rollout", "off"), research=True)
    # weight of the motor channels' squared errors in the training loss (the pose channels weigh 1): the
    # next motor output is the autopilot's decision, not the vehicle's dynamics; 1 = every channel alike
    motor_loss_weight: float = _f(0.1, min=0.0)
    # > 0: Huber loss (squared below this many target stds, linear above) in training and validation,
    # so the few samples of a GPS glitch do not steer the fit; 0 = squared error (the paper)
    huber_delta: float = _f(1.0, min=0.0)
    # > 0: Gaussian noise of this std (in the network inputs' z-scores) added to every training batch's
    # inputs (augmentation against sensor noise; every training mode); 0 = off (the paper)
    input_noise: float = _f(0.0, min=0.0, research=True)
    # > 0: early stopping / best epoch on the validation pose MSE at the last step of rollouts of this
    # many steps (MDK/Koopman: the latent rollout) instead of the one-step loss; 0 = one-step (the paper)
    select_horizon: int = _f(0, min=0, research=True)
    # weight of the attitude channels (roll pitch yaw) in the training loss relative to the positions (the
    # motor channels keep motor_loss_weight; scaled to mean 1): on 10 Hz real logs the pose error in state
    # z-scores is nearly all roll/pitch; 1 = every pose channel alike
    attitude_loss_weight: float = _f(1.0, min=0.0)
    # > 0: decoupled weight decay (AdamW) on every parameter, a regularizer for a few flights; 0 = Adam
    weight_decay: float = _f(0.01, min=0.0)
