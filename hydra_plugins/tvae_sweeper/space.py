"""Hydra's sweep syntax as Optuna distributions, and a trial's values back as job overrides."""

# No `from __future__ import annotations`: Hydra's plugin scan runs this module outside
# sys.modules, where dataclasses cannot resolve string annotations.

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import optuna
from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, Override, RangeSweep
from optuna.distributions import (
    BaseDistribution,
    CategoricalDistribution,
    FloatDistribution,
    IntDistribution,
)

from tvae.sweeps import OVERRIDES, SweepError, element

_CATEGORICAL = (type(None), bool, int, float, str)


@dataclass(frozen=True)
class SearchSpace:
    """The swept parameters and the overrides every job of the sweep shares."""

    distributions: dict[str, BaseDistribution]
    fixed: list[str]

    @classmethod
    def parse(cls, params: Mapping[str, Any], arguments: Sequence[str]) -> "SearchSpace":
        """`params` from the sweep file, then the command line: a sweep there (`k=choice(1,2)`)
        replaces the file's entry for k; every other argument is passed to each job as is."""
        distributions: dict[str, BaseDistribution] = {}
        fixed: dict[str, str] = {}
        entries = [f"{k}={v if isinstance(v, str) else _param_value(k, v)}"
                   for k, v in params.items()]
        for line in [*entries, *arguments]:
            override = OVERRIDES.parse_override(line)
            key = override.get_key_element()
            distributions.pop(key, None)
            fixed.pop(key, None)
            if override.is_sweep_override():
                try:  # Optuna's and Python's own checks (low <= high, log > 0, step 0)
                    distributions[key] = _distribution(override)
                except (ValueError, TypeError) as exc:
                    if isinstance(exc, SweepError):
                        raise
                    raise SweepError(f"{line}: {exc}") from None
            else:
                fixed[key] = line
        return cls(distributions, list(fixed.values()))

    def suggest(self, trial: optuna.Trial) -> None:
        """Draw every parameter for the trial (a queued trial's fixed values stay)."""
        for name, d in self.distributions.items():
            if isinstance(d, CategoricalDistribution):
                trial.suggest_categorical(name, d.choices)
            elif isinstance(d, IntDistribution):
                trial.suggest_int(name, d.low, d.high, step=d.step, log=d.log)
            else:
                assert isinstance(d, FloatDistribution)
                trial.suggest_float(name, d.low, d.high, step=d.step, log=d.log)

    def probes(self) -> list[dict[str, Any]]:
        """Parameter sets that between them hold every choice and both ends of every range:
        each parameter's values in turn, the others at their first choice or low end."""
        ends = {name: (d.choices if isinstance(d, CategoricalDistribution) else (d.low, d.high))
                for name, d in self.distributions.items()}
        base = {name: values[0] for name, values in ends.items()}
        probes = [base]
        for name, values in ends.items():
            probes += [{**base, name: v} for v in values[1:] if v != values[0]]
        return probes

    def overrides(self, params: Mapping[str, Any]) -> list[str]:
        """The overrides of one job: the shared ones, then the trial's parameter values."""
        return [*self.fixed, *(f"{k}={element(v)}" for k, v in params.items())]


def _distribution(override: Override) -> BaseDistribution:
    sweep = override.value()
    line = override.input_line
    log = "log" in getattr(sweep, "tags", set())
    if isinstance(sweep, ChoiceSweep):
        bad = [c for c in sweep.list if not isinstance(c, _CATEGORICAL)]
        if bad:
            raise SweepError(f"{line}: choices must be null, bool, int, float or str, got {bad}")
        if log:
            raise SweepError(f"{line}: tag(log, ...) needs range() or interval(), not choice()")
        return CategoricalDistribution(list(sweep.list))
    if isinstance(sweep, RangeSweep):
        values = list(sweep.range())
        if not values:
            raise SweepError(f"{line}: the range is empty")
        low, high, step = min(values), max(values), abs(sweep.step)
        integers = all(isinstance(v, int) for v in values)
        if log and not (integers and step == 1):
            raise SweepError(f"{line}: tag(log, range()) needs integers with step 1; "
                             f"use tag(log, interval()) for floats")
        if integers:
            return IntDistribution(low, high, log=log, step=step)
        return FloatDistribution(low, high, step=step)
    if isinstance(sweep, IntervalSweep):  # (Hydra reads its bounds as floats)
        return FloatDistribution(float(sweep.start), float(sweep.end), log=log)
    raise SweepError(f"{line}: use choice(), range() or interval() (with tag(log, ...)) to sweep")


def _param_value(key: str, value: Any) -> str:
    """A non-string `hydra.sweeper.params` value as an override value, or an error naming it."""
    try:
        return element(value)
    except TypeError as exc:
        raise SweepError(f"hydra.sweeper.params.{key}: {exc} (or a choice(), range() or "
                         f"interval() string)") from None
