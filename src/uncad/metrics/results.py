"""Masked metric results and the protocols that aggregate them (Waymax style).

Every metric returns a :class:`MetricResult`: a value per sample and future step plus masks that
say which entries count. Aggregation is a separate, named step, because the community's tables
differ exactly there (DESIGN.md §7):

* ``stp3`` (ST-P3, VAD, SparseDrive, UncAD tables): samples without a complete future are skipped
  (and counted); the 1 s / 2 s / 3 s column is the mean over steps 1..2, 1..4, 1..6 of the kept
  samples; Avg is the mean of the three columns.
* ``uniad``: the value at exactly step 2, 4, 6 over all samples; a masked step counts as 0 while
  the sample stays in the denominator; Avg is the mean of the three columns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from ..errors import ContractError
from ..scene import check_array


# The unit every rate is stored in (collision, DACR, AP, coverage, recall: 0-1, never percent);
# tables print rates in percent and say so in their column names.
RATE = "fraction"


def json_float(v) -> float | None:
    """``v`` as a JSON number: a float, or None where it is None, NaN or infinite (JSON has no NaN).
    The one rule every metrics ``to_dict`` writes its values with."""
    return None if v is None or not np.isfinite(v) else float(v)


class Protocol(str, Enum):
    """How per-step values become table columns."""

    STP3 = "stp3"
    UNIAD = "uniad"


@dataclass(frozen=True)
class ProtocolConfig:
    """Column definition shared by both protocols: horizon steps and their labels (2 Hz steps)."""

    horizon_steps: tuple = (2, 4, 6)
    labels: tuple = ("1s", "2s", "3s")

    def __post_init__(self) -> None:
        if len(self.horizon_steps) != len(self.labels) or not self.horizon_steps:
            raise ContractError(f"ProtocolConfig.labels: expected one label per horizon step {self.horizon_steps}, got {self.labels}")


@dataclass(frozen=True)
class MetricResult:
    """Per-sample, per-step metric values with validity.

    value        [N, T] float64 (metres for L2, 0/1 for rates)
    unit         "m" or :data:`RATE` ("fraction"): what ``value`` and the aggregated columns hold
    valid        [N, T] bool: the step has ground truth (the ego future exists there)
    sample_valid [N] bool: the metric could score the sample at all (e.g. DACR needs a drivable
                 polygon); invalid samples are excluded from every protocol and counted
    complete     [N] bool: the sample's full future exists (``stp3`` keeps only these)
    """

    name: str
    value: np.ndarray
    valid: np.ndarray
    sample_valid: np.ndarray
    complete: np.ndarray
    unit: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        o = f"MetricResult[{self.name}]"
        n, t = check_array(o, "value", self.value, (None, None), "float", finite=False).shape
        check_array(o, "valid", self.valid, (n, t), "bool")
        check_array(o, "sample_valid", self.sample_valid, (n,), "bool")
        check_array(o, "complete", self.complete, (n,), "bool")

    @property
    def num_samples(self) -> int:
        return int(self.value.shape[0])


@dataclass(frozen=True)
class Aggregate:
    """One table row: ``columns`` maps "1s"/"2s"/"3s"/"avg" to values; counts say who was scored."""

    metric: str
    protocol: Protocol
    columns: dict
    num_scored: int
    num_skipped_incomplete: int
    num_unscorable: int
    unit: str = ""

    def to_dict(self) -> dict:
        return {
            "metric": self.metric,
            "protocol": self.protocol.value,
            "columns": {k: (None if not np.isfinite(v) else float(v)) for k, v in self.columns.items()},
            "num_scored": self.num_scored,
            "num_skipped_incomplete": self.num_skipped_incomplete,
            "num_unscorable": self.num_unscorable,
            "unit": self.unit,
        }


def aggregate(result: MetricResult, protocol: Protocol | str, config: ProtocolConfig = ProtocolConfig()) -> Aggregate:
    """Aggregate a :class:`MetricResult` into table columns under ``protocol`` (see module doc)."""
    protocol = Protocol(protocol)
    steps = config.horizon_steps
    t = result.value.shape[1]
    if max(steps) > t:
        raise ContractError(f"aggregate[{result.name}]: horizon steps {steps} exceed the {t} future steps of the result")
    scorable = result.sample_valid
    num_unscorable = int((~scorable).sum())
    cols: dict = {}
    if protocol is Protocol.STP3:
        keep = scorable & result.complete & result.valid[:, : max(steps)].all(axis=1)
        num_skipped = int((scorable & ~keep).sum())
        v = result.value[keep]
        for h, label in zip(steps, config.labels):
            cols[label] = float(v[:, :h].mean()) if len(v) else float("nan")
        num_scored = int(keep.sum())
    else:
        num_skipped = 0
        v = np.where(result.valid, result.value, 0.0)[scorable]
        for h, label in zip(steps, config.labels):
            cols[label] = float(v[:, h - 1].mean()) if len(v) else float("nan")
        num_scored = int(scorable.sum())
    cols["avg"] = float(np.mean([cols[label] for label in config.labels]))
    return Aggregate(result.name, protocol, cols, num_scored, num_skipped, num_unscorable, result.unit)
