"""What the report's figures share: a style per arm name, the legend beside the panels, and
replicate 0's rows of the thresholds grid."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import pandas as pd

from core.arms import HANDOVER_SEP, split_replicate


@dataclass(frozen=True)
class ArmStyle:
    """How a figure draws one name `<method>[+<rule>]`: a colour per method (none used twice),
    a line style and a marker per hand-over rule, and its legend label."""

    label: str
    color: Any
    ls: str
    marker: str


def arm_styles(names: Iterable[str], labels: Mapping[str, str]) -> dict[str, ArmStyle]:
    """The style of each of `names` (call after `matplotlib.use`)."""
    import matplotlib.pyplot as plt

    names = sorted({str(n) for n in names})
    bases = sorted({n.partition(HANDOVER_SEP)[0] for n in names})
    rules = sorted({n.partition(HANDOVER_SEP)[2] for n in names})  # "" (the default) first
    cmap = plt.get_cmap("tab10" if len(bases) <= 10 else "tab20")
    colours = {b: cmap(k % cmap.N) for k, b in enumerate(bases)}
    styles = {}
    for n in names:
        base, _, rule = n.partition(HANDOVER_SEP)
        k = rules.index(rule)
        label = labels.get(base, base) + (f" + {rule}" if rule else "")
        styles[n] = ArmStyle(label, colours[base], ("-", "--", ":", "-.")[k % 4], "os^DvP"[k % 6])
    return styles


def legend_beside(fig: Any, right: float = 0.76) -> None:
    """Lay `fig`'s panels out left of `right` (a share of its width), the legend beside them:
    a study's ~20 names would cover the points."""
    fig.tight_layout(rect=(0, 0, right, 1))
    fig.legend(loc="center left", bbox_to_anchor=(right + 0.005, 0.5), fontsize=7, frameon=False)


def first_replicate(rows: pd.DataFrame) -> pd.DataFrame:
    """The rows of `rows` whose `name` is replicate 0's (no `.r<k>` suffix)."""
    return rows[[split_replicate(str(n))[1] == 0 for n in rows["name"]]]
