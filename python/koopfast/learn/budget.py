"""The time budget of training, and every rule by which its stages share it.

A `Budget` is a number of seconds on the training clock (`clock.now`) from its start, or no limit
(``seconds=None``; it still measures the time gone). Each stage of training makes one from its
``TrainConfig.time_budget_s`` when it starts and asks it for its time: `Budget.left` (less what
the stage keeps back), `Budget.share` (an equal part of what is left, for the next of several runs
in turn) and `Budget.part` (a fraction of the whole). A stage hands a share on as the next stage's
``time_budget_s``:

- `train_default` gives the dictionary search `TUNING_SHARE` of the budget and each network an equal
  part of the rest less `SCORING_S` (kept for the scoring), both set at the start by the budget
  alone, so that a slower CPU does not move time from the networks to the tuning (`network_share`);
  a network gets less only where the stages before it overran theirs, and trains only where its
  share holds its final refit (`holds_refit`), else hands its share to the next;
- `train_architectures` gives each candidate an equal share of what is left (on Ray, each round of
  tasks an equal part of the whole);
- `train_ensemble` keeps back its merge (`merge_seconds`, at most `MAX_RESERVE` of the budget) and
  gives each member an equal share of the rest; the merged model's validation rollout takes
  `VALIDATION_ROLLOUT_S` of what is left at the end;
- `train` keeps back, before every batch, the epoch's validation and the final refit as measured;
  the "auto" rollout fit's probe runs when `PROBE_AT` of the budget has gone, and the fit it turns on
  takes at most `ROLLOUT_FIT_SHARE` of the budget;
- the refit's stable-rows solve and the rollout fit stop at what their caller's budget leaves them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from . import clock

# The least share a run is given, however late: the first network or member trains at least one
# batch (a model needs one step to be a model at all).
MIN_SHARE_S = 1e-9
# `train_default`: seconds kept back for scoring the candidates and their checks (about a second
# each on the pendulum).
SCORING_S = 3.0
# `train_default`: the dictionary search's share of the budget; its work is counted (a fixed grid, at
# most `default.WIDENINGS` widening steps), and a widening step is skipped where this would not hold
# it with its dictionary's bound (`default.bound_seconds`).
# The tuning took 1.2–6.3 s of the 60 s on InvertedPendulum-v5 and up to 15 s on the 8-state chain of
# benches/bench_default_plants.py.
TUNING_SHARE = 0.25
# `train_default`: a network's final refit takes about `REFIT_FACTOR` times the dictionary's fit on
# all pairs (it lifts every state through the network too and bounds more rows); a network is
# trained only where its share holds that and `MIN_TRAINING_S` of training.
REFIT_FACTOR = 2.0
MIN_TRAINING_S = 5.0
# `train_ensemble`'s merge, on top of the measured refit of all members: the stable-rows solve (its
# first L-BFGS run, about a second) and the merged members' lifting, about `MEMBER_MERGE_S` each;
# all with a margin of `MERGE_MARGIN` (the rollout fit's own time limit bounds it: no margin there
# once the probe has decided).
STABLE_ROWS_S = 1.0
MEMBER_MERGE_S = 0.15
MERGE_MARGIN = 1.5
# The most of the budget the merge keeps back, so that a short budget still trains members.
MAX_RESERVE = 0.5
# The merged model's validation rollout, after the refit.
VALIDATION_ROLLOUT_S = 1.0
# rollout_fit_iterations="auto": its probe runs once this share of the budget (less an epoch's
# validation) has gone; the fit it turns on takes at most `ROLLOUT_FIT_SHARE` of the budget.
PROBE_AT = 0.5
ROLLOUT_FIT_SHARE = 0.4


def _now() -> float:
    return clock.now()  # read at call time, so a test's simulated clock counts


@dataclass
class Budget:
    """`seconds` of wall time on the training clock from `start` (default: now), or no limit.

    Parameters
    ----------
    seconds : float or None
        The budget; None: no limit.
    start : float, optional
        Its start on `clock.now`'s scale; a resumed run moves it back by the time trained before.
    """

    seconds: float | None
    start: float = field(default_factory=_now)

    @property
    def limited(self) -> bool:
        """Whether there is a limit."""
        return self.seconds is not None

    def elapsed(self) -> float:
        """Seconds gone since `start`."""
        return clock.now() - self.start

    def left(self, keep: float = 0.0) -> float | None:
        """Seconds left, less `keep` (may be negative); None without a limit."""
        if self.seconds is None:
            return None
        return self.seconds - (clock.now() - self.start) - keep

    def share(self, parts: int, keep: float = 0.0) -> float | None:
        """An equal part of what is left (less `keep`) for the first of `parts` runs in turn, at
        least `MIN_SHARE_S`; None without a limit."""
        left = self.left(keep)
        return None if left is None else max(left / parts, MIN_SHARE_S)

    def holds(self, seconds: float) -> bool:
        """Whether `seconds` more end within the budget (always without a limit)."""
        left = self.left(keep=seconds)
        return left is None or left >= 0

    def part(self, fraction: float) -> float | None:
        """`fraction` of the whole budget; None without a limit."""
        return None if self.seconds is None else fraction * self.seconds


def network_share(budget: Budget, networks: int) -> float | None:
    """Each of `train_default`'s `networks` networks' share of `budget`, set at its start by the
    budget alone: an equal part of what the tuning's `TUNING_SHARE` and the scoring's `SCORING_S`
    leave (None without a limit)."""
    if budget.seconds is None:
        return None
    return max(((1 - TUNING_SHARE) * budget.seconds - SCORING_S) / networks, MIN_SHARE_S)


def refit_seconds_needed(fit_s: float) -> float:
    """The share a `train_default` network needs to be trained at all: its final refit (from
    `fit_s`, the dictionary's fit on all pairs) and a few batches."""
    return REFIT_FACTOR * fit_s + MIN_TRAINING_S


def holds_refit(budget_s: float | None, fit_s: float) -> bool:
    """Whether a `train_default` network's share `budget_s` (None: no limit) holds its final refit
    and a few batches (`refit_seconds_needed`)."""
    return budget_s is None or budget_s >= refit_seconds_needed(fit_s)


def merge_seconds(refit_s: float, members: int, rollout_s: float) -> float:
    """The seconds `train_ensemble` keeps back for its merge: the members' refit `refit_s` on the
    whole training set, the stable-rows solve, the members' lifting and the rollout fit `rollout_s`,
    with the margin."""
    return MERGE_MARGIN * (merge_rest_seconds(refit_s, members) + rollout_s)


def merge_rest_seconds(refit_s: float, members: int) -> float:
    """The merge's expected seconds besides the rollout fit, without the margin."""
    return refit_s + STABLE_ROWS_S + MEMBER_MERGE_S * members
