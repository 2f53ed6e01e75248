"""A claim and its values, each with the place in the stage results it came from, and
the number formats the claims and the tables share."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from pendulab.stats import clopper_pearson

__all__ = [
    "DIFFERS", "NOT_COMPARABLE", "NOT_REPRODUCED", "REPRODUCED", "Claim", "count", "dist",
    "fixed", "interval_cell", "lookup", "num", "pct", "seeds_word", "table",
]

REPRODUCED, NOT_REPRODUCED, DIFFERS = "reproduced", "not reproduced", "differs"
#: A claim resting on a number printed for the paper's plant, on a study of another plant
#: (:mod:`pendulab.study.report.plant`): measured and shown, not judged.
NOT_COMPARABLE = "not comparable"


def lookup(results: Mapping[str, Any], source: str) -> Any:
    """The value at ``"stage:key.key..."`` in the stage results (list indices allowed).

    >>> lookup({"roa": {"seeds": [3, 5]}}, "roa:seeds.1")
    5
    """
    stage, _, path = source.partition(":")
    value: Any = results[stage]
    for part in path.split(".") if path else []:
        value = value[int(part)] if isinstance(value, list) else value[part]
    return value


@dataclass
class Claim:
    """One statement of the paper and what this run measured."""

    id: str
    title: str
    paper: str
    measured: str = ""
    verdict: str = ""
    reason: str = ""
    values: dict[str, dict[str, Any]] = field(default_factory=dict)

    def add(self, results: Mapping[str, Any], name: str, source: str) -> Any:
        """The value at ``source`` (see :func:`lookup`), recorded under ``name``."""
        v = lookup(results, source)
        self.values[name] = {"value": v, "source": source}
        return v

    def read(self, results: Mapping[str, Any], sources: Mapping[str, str]) -> list[Any]:
        """The values of ``{name: source}``, in that order, each recorded (:meth:`add`)."""
        return [self.add(results, name, source) for name, source in sources.items()]

    def judge(self, ok: bool, reason_ok: str, reason_not: str,
              otherwise: str = NOT_REPRODUCED) -> None:
        """``reproduced`` for the reason ``reason_ok``, else ``otherwise`` for ``reason_not``."""
        self.verdict, self.reason = (REPRODUCED, reason_ok) if ok else (otherwise, reason_not)


def pct(x: float | None) -> str:
    """A fraction as a percentage, ``"n/a"`` for none.

    >>> pct(0.3141), pct(None)
    ('31.4 %', 'n/a')
    """
    return "n/a" if x is None else f"{100 * x:.1f} %"


def num(x: float | None, spec: str = ".3g") -> str:
    """A number in ``spec``, ``"n/a"`` for none."""
    return "n/a" if x is None else format(x, spec)


def fixed(digits: int, suffix: str = "") -> Callable[[float], str]:
    """A number format: ``digits`` decimals, then ``suffix``.

    >>> fixed(0, " V/s")(12.6)
    '13 V/s'
    """
    return lambda v: f"{v:.{digits}f}{suffix}"


def count(k: int, n: int) -> str:
    """A count as a count: ``k/n``, with the 95 % Clopper-Pearson interval on the rate
    when there is more than one trial (a median of counts over seeds would read "1 [0.05,
    1.95] runs").

    >>> count(3, 5), count(0, 1), count(0, 0)
    ('3/5 (95 % CI 15–95 %)', '0/1', '0/0')
    """
    if n <= 1:
        return f"{k}/{n}"
    low, high = clopper_pearson(k, n)
    return f"{k}/{n} (95 % CI {100 * low:.0f}–{100 * high:.0f} %)"


def seeds_word(seeds: Sequence[Any]) -> str:
    """``seed 2`` or ``seeds 2, 5``; ``no seed`` for none.

    >>> seeds_word([]), seeds_word(["2"]), seeds_word([2, 5])
    ('no seed', 'seed 2', 'seeds 2, 5')
    """
    if not seeds:
        return "no seed"
    return ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(map(str, seeds))


def dist(d: Mapping[str, Any], fmt: Callable[[Any], str] = pct, why_missing: str = "") -> str:
    """``median [low, high] over n seeds`` of a statistic over seeds; seeds without a
    value are said in place, with ``why_missing`` when given.

    >>> dist({"median": 0.5, "low": 0.25, "high": 0.75, "n": 4})
    '50.0 % [25.0 %, 75.0 %] over 4 seeds'
    >>> dist({"median": 0.5, "low": 0.5, "high": 0.5, "n": 1, "missing": 1}, why_missing="unstable")
    '50.0 % (1 seed; 1 more without a value: unstable)'
    """
    missing = (d or {}).get("missing") or 0
    gap = (f"{missing} more without a value" + (f": {why_missing}" if why_missing else "")
           if missing else "")
    if not d or d.get("median") is None:
        return f"n/a ({gap})" if gap else "n/a"
    if d["n"] == 1:
        return f"{fmt(d['median'])} (1 seed{'; ' + gap if gap else ''})"
    return (f"{fmt(d['median'])} [{fmt(d['low'])}, {fmt(d['high'])}] over {d['n']} "
            "seeds" + (f" ({gap})" if gap else ""))


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table.

    >>> print(table(["a", "b"], [[1, "|x|"]]), end="")
    | a | b |
    |---|---|
    | 1 | \\|x\\| |
    """
    def cell(c: Any) -> str:  # a pipe inside a cell (|x|) would end it
        return str(c).replace("|", "\\|")

    out = ["| " + " | ".join(cell(c) for c in header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def interval_cell(cell: Mapping[str, Any], fmt: Callable[[float], str]) -> str:
    """An IQM cell as ``v [low, high]``, ``-`` where nothing was measured.

    >>> interval_cell({"iqm": 0.5, "low": 0.25, "high": 1.0}, str), interval_cell({}, str)
    ('0.5 [0.25, 1.0]', '-')
    """
    if cell.get("iqm") is None:
        return "-"
    if cell.get("low") is None or cell["low"] == cell["high"]:
        return fmt(cell["iqm"])
    return f"{fmt(cell['iqm'])} [{fmt(cell['low'])}, {fmt(cell['high'])}]"
