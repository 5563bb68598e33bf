"""Which model the twin predicts with: the swap of an accepted evolution and its probation.

``ModelSwap`` owns that state in one place: the current model, the model an accepted evolution replaced
while it is on probation (with both models' error sums), and the rollouts the fine-tune's thread prepared
for the new model (handed once to the live predictions source, mdk_mav.twin.predictions).

Probation (evolution.probation_s, ours): an accepted evolution is swapped in at once, but the old model
keeps predicting in the shadow for probation_s seconds of sample time from the step of the swap; then
the one whose Error term (one-step and H-step errors over those samples, scaled as in C) is lower stays,
and a losing new model is reverted (counter ``reverted``, else ``kept``). The held-out slice of the
fine-tune's own window says whether it fits what just happened; the probation whether it still fits
what comes next. The twin does not trigger during a probation: one evolution on trial at a time.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mdk_mav import log
from mdk_mav.credibility.meter import CredibilityMeter
from mdk_mav.twin.evolution import FinetuneResult

logger = log.get(__name__)


class Probation:
    """A swapped-in evolution on trial against ``old``, the model it replaced. ``until`` is None until
    the twin starts its clock at the end of the swap's step."""

    def __init__(self, old: Any, until: float | None = None) -> None:
        self.old = old
        self.until = until
        self.pred: tuple = (None, None)  # the old model's predictions of the next sample
        self.n = self.nh = 0
        self.e1_new = self.e1_old = self.eh_new = self.eh_old = 0.0

    def add(self, meter: CredibilityMeter, x, new, new_h, old, old_h) -> None:
        """One scored sample x with the new and the old model's one-step and H-step predictions of it."""
        if new is None or old is None:
            return
        both_h = new_h is not None and old_h is not None
        e1n, ehn = meter.sample_errors(x, new, new_h if both_h else None)
        e1o, eho = meter.sample_errors(x, old, old_h if both_h else None)
        self.n += 1
        self.e1_new += e1n
        self.e1_old += e1o
        if both_h:
            self.nh += 1
            self.eh_new += ehn
            self.eh_old += eho

    def scores(self, meter: CredibilityMeter) -> tuple[float, float]:
        """(new, old) scaled Error terms over the probation samples; (0, 0) with none scored."""
        if self.n == 0:
            return 0.0, 0.0
        hn = self.eh_new / self.nh if self.nh else None
        ho = self.eh_old / self.nh if self.nh else None
        return (meter.error_term(self.e1_new / self.n, hn), meter.error_term(self.e1_old / self.n, ho))


class ModelSwap:
    """The current model, the probation and the prepared rollouts; see the module docstring.

    ``counters`` (the twin's): ``kept`` / ``reverted`` per decided probation."""

    def __init__(self, model: Any, probation_s: float, counters: dict) -> None:
        self.model = model
        self.probation_s = float(probation_s)
        self.counters = counters
        self.probation: Probation | None = None
        self.prepared: Any = None  # FinetuneResult.prepared of the last swap, until the source takes it

    def accept(self, r: FinetuneResult | None) -> bool:
        """Swap in an accepted fine-tune's model (a single reference assignment). True = swapped."""
        if r is None or not r.accepted:
            return False
        if self.probation_s > 0:
            self.probation = Probation(self.model)
        self.model = r.model
        self.prepared = r.prepared
        return True

    def take_prepared(self) -> Any:
        p, self.prepared = self.prepared, None
        return p

    def start(self, t: float) -> None:
        """End of a step: a probation swapped in at it starts its clock."""
        p = self.probation
        if p is not None and p.until is None:
            p.until = float(t) + self.probation_s

    def score(self, meter: CredibilityMeter, x: np.ndarray, y_hat, y_hat_h) -> None:
        """A scored sample during a running probation: the current model's predictions against the
        old one's (made at the previous step)."""
        p = self.probation
        if p is not None and p.until is not None:
            p.add(meter, x, y_hat, y_hat_h, *p.pred)

    def decide(self, t: float | None, meter: CredibilityMeter, force: bool = False) -> bool:
        """At the end of a probation (or ``force``): keep the new model or revert. True = reverted."""
        p = self.probation
        if p is None or p.until is None or (not force and (t is None or t < p.until)):
            return False
        self.probation = None
        new, old = p.scores(meter)
        revert = p.n > 0 and old < new
        self.counters["reverted" if revert else "kept"] += 1
        logger.info("evolution_probation", outcome="reverted" if revert else "kept", samples=p.n,
                    error_term_new=round(new, 4), error_term_old=round(old, 4))
        if revert:
            self.model = p.old
        return revert

    def reset(self, meter: CredibilityMeter) -> None:
        """A gap: a running probation is decided on the samples it has; one not started yet is dropped."""
        self.decide(None, meter, force=True)
        self.probation = None
